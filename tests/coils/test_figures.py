"""Paper figures (coils.figures) and the coils-figures command line."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from matplotlib.collections import LineCollection
from matplotlib.contour import ContourSet
from matplotlib.figure import Figure
from matplotlib.image import imread

import coils
from coils import figures
from coils.figures_cli import main
from coils.simulate import learned_closed_loop, rollout, true_closed_loop

N, T_FINAL = 3, 2.0  # short simulations keep the file fast; the defaults run in the CLI test


def tiny_model(system="vanderpol", seed=0):
    torch.manual_seed(seed)
    system = coils.get_system(system)
    return coils.CoILSModel(system, coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8),
                                                      hidden_v=(8, 8)))


@pytest.fixture(scope="module")
def model():
    return tiny_model()


@pytest.fixture(scope="module")
def vdp():
    return coils.get_system("vanderpol")


def stream_segments(ax):
    return sum(len(c.get_segments()) for c in ax.collections if isinstance(c, LineCollection))


def test_vector_fields_two_streamline_panels_and_a_colour_bar(model, vdp):
    fig = figures.vector_fields(model, vdp, grid=21)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    for ax in fig.axes[:2]:
        assert stream_segments(ax) > 50
        assert ax.get_xlabel() == "$z$" and ax.get_ylabel() == r"$\dot{z}$"
        assert ax.get_xlim() == pytest.approx((-1.3, 1.3))
    assert "True closed loop" in fig.axes[0].get_title()
    assert "Learned closed loop" in fig.axes[1].get_title()
    assert "speed" in fig.axes[2].get_ylabel()
    fig.canvas.draw()


def test_trajectories_have_two_lines_per_initial_state_in_every_axis(model, vdp):
    fig = figures.trajectories(model, vdp, n=N, seed=3, t_final=T_FINAL)
    assert len(fig.axes) == vdp.state_dim + 1
    for ax in fig.axes:
        assert len(ax.lines) == 2 * N
        assert all(len(line.get_xdata()) == 201 for line in ax.lines)
    assert [ax.get_ylabel() for ax in fig.axes] == ["$z$", r"$\dot{z}$", r"$\|x\|$"]
    assert fig.axes[-1].get_xlabel() == "time t"
    assert len(fig.axes[0].get_legend().get_texts()) == 2


def test_trajectory_lines_are_the_rollouts_of_both_closed_loops(model, vdp):
    """Seeded uniform initial states; lines equal coils.rollout of the float64 copy exactly."""
    fig = figures.trajectories(model, vdp, n=N, seed=3, t_final=T_FINAL)
    x0 = np.random.default_rng(3).uniform(vdp.x_lb, vdp.x_ub, (N, 2))
    model64 = copy.deepcopy(model).double()
    true = rollout(true_closed_loop(vdp, model64), x0, T_FINAL)
    learned = rollout(learned_closed_loop(model64), x0, T_FINAL)
    lines = fig.axes[0].lines
    for j in range(N):
        np.testing.assert_array_equal(lines[2 * j].get_ydata(), true.x[:, j, 0])
        np.testing.assert_array_equal(lines[2 * j + 1].get_ydata(), learned.x[:, j, 0])
        assert lines[2 * j].get_linestyle() == "-" and lines[2 * j + 1].get_linestyle() == "--"
    norms = fig.axes[-1].lines[1].get_ydata()
    np.testing.assert_allclose(norms, np.linalg.norm(learned.x[:, 0], axis=-1))


def test_trajectories_on_lyapunov_draw_n_paths_over_contours(model, vdp):
    fig = figures.trajectories_on_lyapunov(model, vdp, n=N, seed=1, t_final=T_FINAL, grid=21)
    assert len(fig.axes) == 3
    for ax in fig.axes[:2]:
        assert len(ax.lines) == N
        assert sum(isinstance(c, ContourSet) for c in ax.collections) == 2  # filled + lines
    assert "V(x)" in fig.axes[2].get_ylabel()


def test_random_network_figure_four_panels_with_colour_bars(model, vdp):
    fig = figures.random_network_figure(model, vdp, grid=21)
    assert len(fig.axes) == 8
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == 4
    assert stream_segments(panels[0]) > 50 and stream_segments(panels[1]) > 50
    titles = " ".join(ax.get_title() for ax in panels)
    assert "Nominal" in titles and "Projected" in titles and "g_V" in titles and "V(x)" in titles
    assert "projection active" in panels[0].get_legend().get_texts()[0].get_text()


def test_caller_model_and_global_state_are_untouched(model, vdp):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng_state = torch.get_rng_state()
    threads = torch.get_num_threads()
    figures.random_network_figure(figures.random_model_like(model, seed=5), vdp, grid=11)
    figures.trajectories(model, vdp, n=1, t_final=0.5)
    assert all(v.dtype == torch.float32 and torch.equal(v, before[k])
               for k, v in model.state_dict().items())
    assert all(p.requires_grad for p in model.parameters())
    assert torch.equal(torch.get_rng_state(), rng_state)
    assert torch.get_num_threads() == threads


def test_three_state_system_plots_the_slice_and_mismatch_is_an_input_error(three_state_system):
    model3 = coils.CoILSModel(three_state_system, coils.ModelConfig(
        hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    fig = figures.vector_fields(model3, three_state_system, grid=11)
    assert "slice" in fig.get_suptitle()
    assert [ax.get_xlabel() for ax in fig.axes[:2]] == ["$x_{1}$"] * 2
    assert len(figures.trajectories(model3, three_state_system, n=2, t_final=0.5).axes) == 4
    with pytest.raises(coils.InputError, match="does not fit"):
        figures.vector_fields(model3, coils.get_system("vanderpol"))


@pytest.mark.parametrize("kwargs", [dict(grid=2), dict(grid=10.5)])
def test_bad_grid_is_an_input_error(model, vdp, kwargs):
    with pytest.raises(coils.InputError, match="grid"):
        figures.vector_fields(model, vdp, **kwargs)


@pytest.mark.slow
def test_save_all_writes_non_uniform_pngs(model, vdp, tmp_path):
    paths = figures.save_all(model, vdp, tmp_path / "out", seed=2, grid=21, n=N, t_final=T_FINAL)
    assert [p.name for p in paths] == list(figures.FILE_NAMES)
    for path in paths:
        assert path.is_file() and path.stat().st_size > 10_000
        pixels = imread(path)
        assert pixels.ndim == 3 and pixels.shape[0] > 300 and pixels.std() > 0.05
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(coils.InputError, match="not a directory"):
        figures.save_all(model, vdp, blocker)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, model):
    path = tmp_path_factory.mktemp("model") / "model.pt"
    coils.save_checkpoint(path, model, train_config=None, dataset={}, metrics={})
    return path


@pytest.mark.slow
def test_cli_writes_the_figures_and_prints_their_paths(model_file, tmp_path, capsys):
    out = tmp_path / "figs"
    assert main([str(model_file), "--system", "vanderpol", "-o", str(out), "--seed", "1"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(out / name) for name in figures.FILE_NAMES]
    assert all((out / name).stat().st_size > 10_000 for name in figures.FILE_NAMES)


def test_cli_missing_model_is_one_line_exit_2(tmp_path, capsys):
    assert main([str(tmp_path / "absent.pt"), "-o", str(tmp_path / "figs")]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("coils-figures: error: model file not found")
    assert not (tmp_path / "figs").exists()


@pytest.mark.parametrize("args", [["--system", "nosuch"], ["-o", "FILE"]])
def test_cli_bad_system_or_output_file_exit_2(model_file, tmp_path, capsys, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "taken"
    blocker.write_text("not a directory")
    args = [str(blocker) if a == "FILE" else a for a in args]
    assert main([str(model_file), *args]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("coils-figures: error: ")
    assert blocker.read_text() == "not a directory"


def test_traced_rollout_falls_back_when_the_trace_froze_a_branch():
    """A field whose Python branch depends on the state cannot be traced faithfully: the
    check along the trajectory must catch it and return the eager rollout."""
    def field(x):
        return -x if float(x[0, 0]) > 0.5 else x

    x0, bound = np.array([[1.0, 1.0]]), np.array([100.0, 100.0])
    expected = rollout(field, x0, 2.0, 0.01, bound)
    result = figures._rollout(field, x0, 2.0, 0.01, bound)
    np.testing.assert_array_equal(result.x, expected.x)
    smooth = figures._rollout(lambda x: -x, x0, 1.0, 0.01, bound)
    np.testing.assert_array_equal(smooth.x, rollout(lambda x: -x, x0, 1.0, 0.01, bound).x)


def test_cli_bad_seed_is_a_usage_error(model_file, capsys):
    assert main([str(model_file), "--seed", "-1"]) == 2
    assert "nonnegative" in capsys.readouterr().err
