"""The refinement of the region checks' cells (verify/bounds/_cells.py) from three dimensions on,
and its chunks as tasks on a Dask cluster (verify/_cell_pool.py).

* A round takes the candidates of lowest V as a stable sort would, without sorting them all.
* From three dimensions on a cell is halved along the side its enclosure names (where the bound
  that keeps it open spreads most; its widest side relative to X where none is named; in the
  plane it is quartered, as before), and the children tile their parent exactly; on the closed
  form of three states that certifies the level in a twentieth of the widest side's cells.
* The touching pairs of a partition's cells, found class by class of size, are exactly the
  pairs that share a point (brute force), in two to four dimensions.
* A set of cells is cut into chunks that depend on its count alone: in the plane ``batch`` at a
  time, from three dimensions on equal ones, eight while they keep 256 cells each.
* Classified chunk by chunk through a pool (here one that runs the worker's task in this
  process), the partition is bit for bit the one classified in one piece; on a two-worker
  LocalCluster the certificate of a three-state system is the single-process one.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings as hypothesis_settings, strategies as st

import coils
from verify import certify
from verify._cell_pool import classify_task
from verify._settings import VerifySettings
from verify.arithmetic._extract import model_spec
from verify.arithmetic._partition import grid_boxes
from verify.bounds._cells import (MIN_CHUNK, ROUND_CHUNKS, _lowest, certified_region, check_cells, chunks, round_cells,
                                 split_axes, split_cells, touching_pairs)
from verify.certificate import system_record
from grid_fixtures import zero_model

TINY = coils.ModelConfig(hidden_f=(8, 8), hidden_u=(8, 8), hidden_v=(8, 8))


@given(st.integers(0, 40_000), st.sampled_from([256, 2048]), st.integers(2, 6))
def test_chunks_tile_the_cells_in_order_and_hold_at_most_a_batch(count, batch, dims):
    parts = chunks(count, batch, dims)
    assert [i for part in parts for i in range(part.start, part.stop)] == list(range(count))
    sizes = [part.stop - part.start for part in parts]
    assert all(0 < size <= batch for size in sizes)
    if dims == 2:
        assert sizes[:-1] == [batch] * (len(sizes) - 1)  # the plane's chunks, as before
    elif count:
        assert max(sizes) - min(sizes) <= 1  # equal: no worker waits on a short last chunk
        assert len(parts) == max(-(-count // batch), min(ROUND_CHUNKS, -(-count // MIN_CHUNK)))
        if count >= ROUND_CHUNKS * MIN_CHUNK:
            assert len(parts) >= ROUND_CHUNKS


@hypothesis_settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=1, max_size=60), st.integers(1, 70))
def test_the_lowest_candidates_are_a_stable_sorts_first(values, count):
    values = np.array(values, float)  # many ties: the order among equal values must be the index order
    index = np.arange(len(values)) * 3 + 1
    expected = index[np.argsort(values, kind="stable")[:count]]
    assert np.array_equal(_lowest(values, index, count), expected)


def test_from_three_dimensions_a_cell_is_halved_along_its_widest_side_relative_to_x():
    width = np.array([2.0, 1.0, 4.0])
    lo, hi = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.array([[1.0, 0.9, 1.0], [0.4, 0.5, 1.2]])
    child_lo, child_hi = split_cells(lo, hi, width)
    assert len(child_lo) == 4  # two children each
    # relative widths: (0.5, 0.9, 0.25) -> axis 1; (0.2, 0.5, 0.3) -> axis 1
    assert np.array_equal(child_hi[0], [1.0, 0.45, 1.0]) and np.array_equal(child_lo[2], [0.0, 0.45, 0.0])
    assert np.array_equal(child_hi[1], [0.4, 0.25, 1.2]) and np.array_equal(child_lo[3], [0.0, 0.25, 0.0])
    planar_lo, _ = split_cells(lo[:, :2], hi[:, :2], width[:2])
    assert len(planar_lo) == 8  # the plane keeps its quarters


def test_a_cell_is_halved_where_its_limiting_bound_spreads_most_and_near_ties_are_ties():
    """split_axes: slope bound times width, of Vdot where the decrease is unproven and of V where it
    is proven; scores equal to SPLIT_SCORE_BITS bits are a tie (the first side), so that a
    difference in the last bits, as another CPU's kernels make, picks the same side."""
    lo, hi = np.zeros((3, 3)), np.array([[1.0, 2.0, 1.0], [1.0, 2.0, 1.0], [1.0, 1.0, 1.0]])
    v_slope = np.array([[5.0, 1.0, 1.0], [5.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    vdot_slope = np.array([[1.0, 1.0, 3.0], [1.0, 1.0, 3.0], [1.0, 1.0 + 2.0**-40, 1.0]])
    decreasing = np.array([True, False, False])
    assert split_axes(lo, hi, v_slope, vdot_slope, decreasing).tolist() == [0, 2, 0]
    assert split_axes(lo, hi, v_slope, vdot_slope * (1 + 2.0**-12), decreasing).tolist() == [0, 2, 0]
    child_lo, child_hi = split_cells(lo[:2], hi[:2], np.ones(3), np.array([0, 2]))
    assert child_hi[:2].tolist() == [[0.5, 2.0, 1.0], [1.0, 2.0, 0.5]]
    assert child_lo[2:].tolist() == [[0.5, 0.0, 0.0], [0.0, 0.0, 0.5]]


def test_three_states_certify_the_closed_form_level_in_a_twentieth_of_the_widest_sides_cells(tmp_path):
    """The closed form xdot = A x + B u (A + A^T = -2 I) with V = eps_pd ||x||^2: the exact level
    is eps_pd (the inscribed ball). Halving where the limiting bound spreads most reaches 1% of it
    in 4,764 cells (level 0.4981); halving the widest side took 109,922 (level 0.4958), measured
    side by side on this system."""
    system = linear3_system(tmp_path)
    model = zero_model(system)
    exact = model.config.eps_pd
    cells = check_cells(model_spec(model), system, 0.05, target_level=exact, max_cells=200_000)
    level = certified_region(cells, 0.05).level
    assert 0.99 * exact <= level < exact
    assert cells.cells_evaluated < 10_000


def random_partition(n: int, rounds: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    width = np.full(n, 2.3)
    lo, hi = grid_boxes(np.full(n, -1.0), np.full(n, 1.3), 3)
    for _ in range(rounds):
        take = rng.random(len(lo)) < 0.3
        child_lo, child_hi = split_cells(lo[take], hi[take], width)
        lo, hi = np.vstack([lo[~take], child_lo]), np.vstack([hi[~take], child_hi])
    return lo, hi


@pytest.mark.parametrize("n", [2, 3, 4])
def test_split_children_tile_x_and_touching_pairs_are_exactly_those_sharing_a_point(n):
    lo, hi = random_partition(n, 6 if n < 4 else 4, seed=n)
    assert np.prod(hi - lo, axis=1).sum() == pytest.approx(2.3**n, rel=1e-12)
    found = {tuple(sorted(pair)) for pair in touching_pairs(lo, hi).tolist()}
    meets = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    expected = {(i, j) for i, j in zip(*np.nonzero(np.triu(meets, 1)))}
    assert found == expected and len(found) > len(lo)


def unicycle_model(seed: int = 3) -> coils.CoILSModel:
    torch.manual_seed(seed)
    return coils.CoILSModel(coils.get_system("unicycle"), TINY).double().eval()


class InProcessPool:
    """A pool that runs the cluster's task here, one chunk at a time, and counts the chunks."""

    def __init__(self) -> None:
        self.chunks = 0

    def classify(self, spec, system, lo, hi, excluded_radius, batch):
        shared = (spec, dict(system.spec), system_record(system))
        parts = [classify_task(shared, lo[i:i + batch], hi[i:i + batch], excluded_radius)
                 for i in range(0, len(lo), batch)]
        self.chunks += len(parts)
        return tuple(np.concatenate(column) for column in zip(*parts))


LINEAR3_FILE = """
import coils

def rhs(x, u, m, p):
    return [-x[0] + 0.5 * x[1], -0.5 * x[0] - x[1] + 0.3 * x[2] + u[0], -0.3 * x[1] - x[2]]

LINEAR3 = coils.System(name="linear3", formula="xdot = A x + B u, A + A^T = -2 I, B = e_2",
                       x_lb=(-1, -1, -1), x_ub=(1, 1, 1), u_lim=(1.0,), rhs=rhs)
"""


def linear3_system(folder) -> coils.System:
    """LINEAR3 from a file, so that a fresh process (a worker) rebuilds it from its spec."""
    (folder / "linear3.py").write_text(LINEAR3_FILE)
    return coils.get_system(f"{folder / 'linear3.py'}:LINEAR3")


@pytest.mark.slow
def test_cells_classified_chunk_by_chunk_give_the_same_partition(tmp_path):
    """With the all-zero model, Vdot = -||x||^2 on LINEAR3: the refinement goes on toward the
    inscribed ball's level (0.5), round after round."""
    model = zero_model(linear3_system(tmp_path))
    spec, system = model_spec(model), model.system
    kwargs = dict(target_level=0.5, max_cells=3 * round_cells(3, 256), batch=256)
    alone = check_cells(spec, system, 0.05, **kwargs)
    pool = InProcessPool()
    pooled = check_cells(spec, system, 0.05, pool=pool, **kwargs)
    assert pool.chunks >= 3 * 8  # the rounds were cut into chunks
    for name in ("lo", "hi", "v_lo", "v_hi", "vdot_hi", "state", "on_boundary"):
        assert np.array_equal(getattr(alone, name), getattr(pooled, name)), name
    assert alone.cells_evaluated == pooled.cells_evaluated


@pytest.mark.slow
def test_the_grid_check_of_a_three_state_system_on_two_workers_is_the_single_process_one(tmp_path, capsys):
    """The grid check runs as a task on a two-worker LocalCluster and sends its rounds' chunks
    (8 of at least 256 cells each) to both workers; its certificate is the one written in one process, and
    the progress bar here shows the stage the worker reports. The
    system (a file, so that the workers rebuild it) with the all-zero model has Vdot = -||x||^2,
    so the refinement goes on toward the inscribed ball's level."""
    model = zero_model(linear3_system(tmp_path))
    settings = VerifySettings(grid_max_cells=5_000, time_budget=300)  # 50,000 cells for three states
    single = certify(model, checks=["grid"], settings=settings, workers=1).to_json()
    double = certify(model, checks=["grid"], settings=settings, workers=2, show_progress=True).to_json()
    assert "on the cluster: grid: cells (budget 50000)" in capsys.readouterr().err  # the worker's stage, shown here
    assert double["timings"]["cluster_workers"] == 2
    assert double["checks"]["grid"]["details"]["cells_evaluated"] > 2 * ROUND_CHUNKS * MIN_CHUNK  # rounds in chunks
    single.pop("timings"), double.pop("timings")
    assert double == single


class LosingPool:
    """A pool whose cluster lost the worker of a chunk."""

    def classify(self, spec, system, lo, hi, excluded_radius, batch):
        from types import SimpleNamespace

        from distributed import KilledWorker

        raise KilledWorker("classify_task-0", SimpleNamespace(address="tcp://127.0.0.1:1"), 3)


def test_a_lost_chunk_ends_the_refinement_with_the_clusters_error_never_a_partition():
    """The error reaches the check's task, whose caller makes the check inconclusive
    (verify._cluster.lost): the refinement never returns cells it did not classify."""
    from distributed import KilledWorker

    from verify._cluster import lost, worker_failures

    model = unicycle_model()
    with pytest.raises(worker_failures()) as raised:
        check_cells(model_spec(model), model.system, 0.05, target_level=np.inf, pool=LosingPool())
    assert isinstance(raised.value, KilledWorker)
    assert lost("grid", raised.value).status == "inconclusive"


@pytest.mark.slow
def test_coarse_cells_around_the_excluded_ball_are_refined_before_the_check_gives_up(tmp_path):
    """From two cells per side the cells at the origin are X's octants: V on them reaches 1.5,
    above the sampled level 0.5, though V on the ball is 0.00125. They are split (they are wider
    than the ball) until the ball's cells show V below the level, and the region certifies."""
    from verify.bounds._cells import certified_region

    model = zero_model(linear3_system(tmp_path))
    cells = check_cells(model_spec(model), model.system, 0.05, target_level=0.5, initial=2, rel_tol=0.2,
                        max_cells=50_000)
    region = certified_region(cells, 0.05)
    assert region.inner_level < 0.01 < 0.4 <= region.level <= 0.5
