"""Model files (docs/design.md section 8): round trip, weights_only loading, and every rejected file."""
from __future__ import annotations

import os
import pickle
import zipfile

import numpy as np
import pytest
import torch

from coils import (InputError, TrainConfig, get_system, load_checkpoint, load_model,
                   save_checkpoint)

METRICS = {"validation": {"residual_mean": 0.25, "n": 10}, "final_train_loss": 1.5}
DATASET = {"digest": "ab" * 32, "source": "sampled", "n": 100}


def _outputs(model, system, seed=0):
    generator = torch.Generator().manual_seed(seed)
    lb, ub, u_lim = system.bounds(torch.float32)
    x = lb + (ub - lb) * torch.rand(64, system.state_dim, generator=generator)
    u = u_lim * (2 * torch.rand(64, system.control_dim, generator=generator) - 1)
    with torch.no_grad():
        ev = model.evaluate(x, u)
    return ev.V, ev.grad_V, ev.u_star, ev.f_hat, ev.f_star


@pytest.fixture
def saved(tmp_path, make_model):
    model = make_model("pendulum", 5, alpha=5.0)
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, train_config=TrainConfig(epochs=3, seed=9), dataset=DATASET,
                    metrics=METRICS)
    return path, model


def _expect_input_error(path, system=None, *fragments):
    with pytest.raises(InputError) as info:
        load_checkpoint(path, system)
    message = str(info.value)
    assert message and "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


@pytest.mark.parametrize("variant", ["general", "control_affine"])
def test_round_trip_outputs_identical(tmp_path, make_model, variant):
    system = get_system("vanderpol")
    model = make_model("vanderpol", 1, variant=variant)
    save_checkpoint(tmp_path / "m.pt", model, train_config=None, dataset=DATASET, metrics=METRICS)
    loaded = load_model(tmp_path / "m.pt")
    assert loaded.config == model.config
    assert loaded.system.name == "vanderpol"
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    for a, b in zip(_outputs(model, system), _outputs(loaded, system)):
        assert torch.equal(a, b)


def test_round_trip_of_recorded_values(saved):
    path, model = saved
    checkpoint = load_checkpoint(path)
    assert checkpoint.train_config == TrainConfig(epochs=3, seed=9)
    assert checkpoint.metrics == METRICS
    assert checkpoint.dataset == DATASET
    assert checkpoint.model.config.alpha == 5.0
    assert {"torch", "numpy", "python"} <= set(checkpoint.versions)
    assert not checkpoint.model.training


def test_plain_weights_only_load(saved):
    path, model = saved
    payload = torch.load(path, weights_only=True)
    assert isinstance(payload, dict)
    for key, value in model.state_dict().items():
        assert torch.equal(payload["state_dict"][key], value)


def test_load_with_system_override(saved):
    path, model = saved
    for system in ("pendulum", get_system("pendulum")):
        loaded = load_model(path, system)
        for a, b in zip(_outputs(model, get_system("pendulum")), _outputs(loaded, get_system("pendulum"))):
            assert torch.equal(a, b)


def test_user_system_spec_round_trip(tmp_path, three_state_system):
    torch.manual_seed(0)
    from coils import CoILSModel, ModelConfig

    model = CoILSModel(three_state_system, ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    save_checkpoint(tmp_path / "u.pt", model, train_config=None, dataset={}, metrics={})
    spec = three_state_system.spec
    with pytest.raises(InputError, match="never runs code") as refused:  # the record names a file: not imported
        load_model(tmp_path / "u.pt")
    assert spec["path"] in str(refused.value) and "\n" not in str(refused.value)
    loaded = load_model(tmp_path / "u.pt", f"{spec['path']}:{spec['object']}")  # named by the user
    assert loaded.system.name == "linear3" and loaded.state_dim == 3 and loaded.control_dim == 2
    for a, b in zip(_outputs(model, three_state_system), _outputs(loaded, three_state_system)):
        assert torch.equal(a, b)


def test_save_leaves_no_temporary_files_and_may_replace_a_checkpoint(saved, make_model):
    path, _ = saved
    other = make_model("pendulum", 6)
    save_checkpoint(path, other, train_config=None, dataset={}, metrics={})
    assert sorted(os.listdir(path.parent)) == ["model.pt"]
    for key, value in other.state_dict().items():
        assert torch.equal(load_model(path).state_dict()[key], value)


class _WouldRunCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))  # unpickling would create the marker file


def test_code_running_raw_pickle_is_refused(tmp_path):
    marker = tmp_path / "MARKER"
    with open(tmp_path / "evil.pt", "wb") as handle:
        pickle.dump({"format": "coils-model", "format_version": 1, "x": _WouldRunCode(marker)},
                    handle, protocol=2)
    _expect_input_error(tmp_path / "evil.pt")
    assert not marker.exists()
    with open(tmp_path / "evil.pt", "rb") as handle:  # plain pickle would run it: not vacuous
        pickle.load(handle)
    assert marker.exists()


def test_code_running_torch_save_is_refused(tmp_path, saved):
    path, _ = saved
    marker = tmp_path / "MARKER2"
    payload = torch.load(path, weights_only=True)
    payload["metrics"] = {"x": _WouldRunCode(marker)}
    torch.save(payload, tmp_path / "evil2.pt")
    assert not marker.exists()
    _expect_input_error(tmp_path / "evil2.pt")
    assert not marker.exists()
    # the same file does run code when unpickled without restriction (the test is not vacuous)
    torch.load(tmp_path / "evil2.pt", weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.3, 0.6, 0.95, 0.999])
def test_truncated_file(tmp_path, saved, fraction):
    path, _ = saved
    raw = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(raw[: int(len(raw) * fraction)])
    _expect_input_error(tmp_path / "cut.pt")


def test_corrupted_bytes(tmp_path, saved):
    path, _ = saved
    raw = bytearray(path.read_bytes())
    for k in range(100, len(raw), 61):
        raw[k] ^= 0xA5
    (tmp_path / "bad.pt").write_bytes(bytes(raw))
    _expect_input_error(tmp_path / "bad.pt")


@pytest.mark.parametrize("text", [
    "0",
    "#!/bin/sh\necho hello\n",
    "model weights, see README\n",
    "hello world\n",
    "this is not a model\n",
    "abc def ghi",
    "",
])
def test_text_file(tmp_path, text):
    (tmp_path / "notes.pt").write_text(text)
    _expect_input_error(tmp_path / "notes.pt")


def test_foreign_torch_files(tmp_path):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    _expect_input_error(tmp_path / "foreign.pt")
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    _expect_input_error(tmp_path / "tensor.pt")
    with zipfile.ZipFile(tmp_path / "zip.pt", "w") as archive:
        archive.writestr("hello.txt", "hi")
    _expect_input_error(tmp_path / "zip.pt")


def test_other_format_version(tmp_path, saved):
    path, _ = saved
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "v99.pt")
    _expect_input_error(tmp_path / "v99.pt", None, "99")


def test_incomplete_payload(tmp_path, saved):
    path, _ = saved
    payload = torch.load(path, weights_only=True)
    del payload["state_dict"], payload["system"]
    torch.save(payload, tmp_path / "partial.pt")
    _expect_input_error(tmp_path / "partial.pt")


def test_missing_file(tmp_path):
    _expect_input_error(tmp_path / "absent.pt", None, "absent.pt")


def test_other_dimensions(saved, three_state_system, write_system_file):
    path, _ = saved
    _expect_input_error(path, three_state_system, "linear3")
    # same state dimension, two inputs instead of one
    two_inputs = write_system_file("""
        from coils import System
        SYS = System(name="two_inputs", formula="", x_lb=(-4, -4), x_ub=(4, 4), u_lim=(5, 5),
                     rhs=lambda x, u, m, p: [x[1] + u[0], u[1]])
    """, "two_inputs.py")
    _expect_input_error(path, f"{two_inputs}:SYS")


def test_other_input_bound(saved):
    # bicycle has the same dimensions as the pendulum but u_lim 0.4 pi instead of 5
    path, _ = saved
    _expect_input_error(path, "bicycle", "u_lim")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_weights(tmp_path, saved, bad):
    path, _ = saved
    payload = torch.load(path, weights_only=True)
    key = next(k for k in payload["state_dict"] if k.startswith("g_v") and k.endswith("weight"))
    payload["state_dict"][key][0, 0] = bad
    torch.save(payload, tmp_path / "nan.pt")
    _expect_input_error(tmp_path / "nan.pt", None, "NaN")


@pytest.mark.parametrize("content", [
    b"\x00\x01\x02 binary blob",
    b"model weights, see README\n",
    b"hello world\n",
    b"",
])
def test_save_refuses_to_overwrite_a_non_checkpoint(tmp_path, make_model, content):
    path = tmp_path / "precious.pt"
    path.write_bytes(content)
    with pytest.raises(InputError) as info:
        save_checkpoint(path, make_model("vanderpol", 0), train_config=None, dataset={}, metrics={})
    assert "\n" not in str(info.value)
    assert path.read_bytes() == content
    assert os.listdir(tmp_path) == ["precious.pt"]


def test_save_refuses_to_overwrite_a_foreign_torch_file(tmp_path, make_model):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.ones(2)}, path)
    before = path.read_bytes()
    with pytest.raises(InputError):
        save_checkpoint(path, make_model("vanderpol", 0), train_config=None, dataset={}, metrics={})
    assert path.read_bytes() == before


def test_float64_model_round_trip(tmp_path, make_model):
    model = make_model("vanderpol", 2, torch.float64)
    save_checkpoint(tmp_path / "d.pt", model, train_config=None, dataset={}, metrics={})
    loaded = load_model(tmp_path / "d.pt")
    for key, value in model.state_dict().items():
        np.testing.assert_allclose(loaded.state_dict()[key].double().numpy(), value.numpy(), rtol=1e-6)


def test_files_from_before_the_compile_setting_record_eager_training(saved):
    path, _ = saved
    payload = torch.load(path, weights_only=True)
    del payload["train_config"]["compile"]
    torch.save(payload, path)
    assert load_checkpoint(path).train_config == TrainConfig(epochs=3, seed=9, compile=False)


@pytest.mark.parametrize("carry", [True, False])
def test_a_copied_model_file_names_the_same_data(tmp_path, make_model, carry):
    """copy_checkpoint: the copy's dataset record reads the same samples from its new folder;
    the data files beside the source move with it, or (``carry=False``) stay and are named from there."""
    from coils.checkpoint import copy_checkpoint
    from coils.data import recorded_dataset, sample_dataset, save_dataset

    system = get_system("pendulum")
    model = make_model("pendulum", 5, alpha=5.0)
    base, added = sample_dataset(system, 50, 0), sample_dataset(system, 20, 1)
    save_dataset(tmp_path / "data.npz", base)
    save_dataset(tmp_path / "added.npz", added)
    record = {"kind": "refined", "base": {"kind": "file", "path": "data.npz"}, "added": "added.npz", "n": 70}
    save_checkpoint(tmp_path / "model.pt", model, train_config=None, dataset=record, metrics=METRICS)
    (tmp_path / "copy").mkdir()
    copied = copy_checkpoint(tmp_path / "model.pt", tmp_path / "copy" / "model.pt", carry=carry)
    assert sorted(p.name for p in copied) == (["added.npz", "data.npz"] if carry else [])
    assert sorted(p.name for p in (tmp_path / "copy").iterdir()) == sorted(["model.pt"] + [p.name for p in copied])
    again = load_checkpoint(tmp_path / "copy" / "model.pt")
    data, _ = recorded_dataset(dict(again.dataset), system, tmp_path / "copy")
    assert np.array_equal(data.x, base.concat(added).x) and np.array_equal(data.xdot, base.concat(added).xdot)


def test_a_model_file_and_its_system_file_move_together(tmp_path, three_state_system):
    """Found when CI recomputed a data-only certificate in a fresh clone: a model file recorded
    its system file's absolute path, so in another folder the verified system "differed" from
    the model's. The path is recorded relative to the model file now, and a copy renames it."""
    import shutil

    from coils import CoILSModel, ModelConfig
    from coils.checkpoint import copy_checkpoint, system_differences
    from coils.systems import get_system as system_of

    torch.manual_seed(0)
    spec = three_state_system.spec
    here = tmp_path / "here"
    (here / "models").mkdir(parents=True)
    shutil.copy(spec["path"], here / "plant.py")
    system = system_of(f"{here / 'plant.py'}:{spec['object']}")
    model = CoILSModel(system, ModelConfig(hidden_f=(8,), hidden_u=(8,), hidden_v=(8,)))
    save_checkpoint(here / "models" / "m.pt", model, train_config=None, dataset={}, metrics={})
    assert torch.load(here / "models" / "m.pt", weights_only=True)["system"]["path"] == os.path.join("..", "plant.py")
    copy_checkpoint(here / "models" / "m.pt", here / "m.pt")
    shutil.move(here, tmp_path / "there")
    moved = system_of(f"{tmp_path / 'there' / 'plant.py'}:{spec['object']}")
    for where in (tmp_path / "there" / "models" / "m.pt", tmp_path / "there" / "m.pt"):
        recorded = load_checkpoint(where, moved).recorded_system
        assert recorded["path"] == str((tmp_path / "there" / "plant.py").resolve())
        assert system_differences(recorded, moved) == []


def test_a_model_file_written_before_a_setting_existed_records_only_its_own_settings():
    """The bundled Van der Pol model file predates TrainConfig.local_lqr: the loaded TrainConfig
    has the default, but the settings recorded for certificates are the file's own, in
    TrainConfig's order, so that its certificate does not change when TrainConfig grows."""
    from pathlib import Path

    from coils.checkpoint import load_checkpoint, recorded_settings
    from coils.config import TrainConfig

    checkpoint = load_checkpoint(Path(__file__).resolve().parents[2] / "reports" / "vanderpol" / "model.pt")
    assert checkpoint.train_config.local_lqr == "auto"
    assert "local_lqr" not in checkpoint.train_settings and "epochs" in checkpoint.train_settings
    assert recorded_settings(TrainConfig(epochs=7), {"seed": 0, "epochs": 1}) == {"epochs": 7, "seed": 0}
