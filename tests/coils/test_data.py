"""Datasets: seeded sampling over X x U, digests, user files and every bad-input message."""
from __future__ import annotations

import math
import zipfile

import numpy as np
import pytest
import torch

from coils import Dataset, InputError, get_system, load_dataset, sample_dataset
from coils.data import save_dataset

VDP = get_system("vanderpol")


def vanderpol_by_hand(x, u):
    z, zd = x[:, 0], x[:, 1]
    return np.stack([zd, u[:, 0] - z + (1 - z**2) * zd], -1)


def test_sampling_is_seeded():
    a, b = sample_dataset(VDP, 500, seed=3), sample_dataset(VDP, 500, seed=3)
    c = sample_dataset(VDP, 500, seed=4)
    assert a.digest == b.digest
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u) and np.array_equal(a.xdot, b.xdot)
    assert c.digest != a.digest
    assert not np.array_equal(a.x, c.x)
    assert len(a.digest) == 64 and int(a.digest, 16) >= 0


def test_digest_depends_on_every_value_and_on_shape():
    data = sample_dataset(VDP, 50, seed=0)
    for name in ("x", "u", "xdot"):
        arrays = {k: getattr(data, k).copy() for k in ("x", "u", "xdot")}
        arrays[name][17, 0] = np.nextafter(arrays[name][17, 0], np.inf)  # one ulp
        assert Dataset(**arrays).digest != data.digest
    shorter = Dataset(data.x[:-1], data.u[:-1], data.xdot[:-1])
    assert shorter.digest != data.digest


@pytest.mark.parametrize("name", ["vanderpol", "pendulum", "bicycle"])
def test_samples_lie_in_X_times_U_and_fill_it(name):
    system = get_system(name)
    data = sample_dataset(system, 4000, seed=1)
    lb, ub, u_lim = np.array(system.x_lb), np.array(system.x_ub), np.array(system.u_lim)
    assert data.x.shape == (4000, 2) and data.u.shape == (4000, 1) and data.xdot.shape == (4000, 2)
    assert data.x.dtype == np.float64 and len(data) == 4000
    assert np.all((data.x >= lb) & (data.x <= ub))
    assert np.all(np.abs(data.u) <= u_lim)
    # uniform: every coordinate spans nearly its whole interval, means near the centre
    width = np.concatenate([ub - lb, 2 * u_lim])
    both = np.hstack([data.x, data.u])
    centre = np.concatenate([(lb + ub) / 2, np.zeros_like(u_lim)])
    assert np.all(both.max(0) - both.min(0) > 0.98 * width)
    # std of a mean of 4000 uniforms is width / sqrt(12 * 4000) ~ 0.0046 width: allow 5 sigma
    assert np.all(np.abs(both.mean(0) - centre) < 0.025 * width)


@pytest.mark.parametrize("name", ["vanderpol", "pendulum", "bicycle"])
def test_xdot_is_the_true_f(name):
    system = get_system(name)
    data = sample_dataset(system, 300, seed=2)
    expected = system.f(torch.tensor(data.x), torch.tensor(data.u)).numpy()
    np.testing.assert_allclose(data.xdot, expected, rtol=1e-14, atol=1e-14)


def test_xdot_matches_hand_formula():
    data = sample_dataset(VDP, 300, seed=5)
    np.testing.assert_allclose(data.xdot, vanderpol_by_hand(data.x, data.u), rtol=1e-13, atol=1e-13)


def test_dataset_is_read_only_and_splits_disjointly():
    data = sample_dataset(VDP, 101, seed=0)
    with pytest.raises(ValueError):
        data.x[0, 0] = 1.0
    train, val = data.split(0.1, seed=0)
    assert len(train) + len(val) == 101 and len(val) == 10
    rows = {tuple(r) for r in np.hstack([data.x, data.u])}
    train_rows = {tuple(r) for r in np.hstack([train.x, train.u])}
    val_rows = {tuple(r) for r in np.hstack([val.x, val.u])}
    assert train_rows | val_rows == rows and not train_rows & val_rows


# ---------------------------------------------------------------------------------------------
# Files


def test_npz_round_trip(tmp_path):
    data = sample_dataset(VDP, 200, seed=0)
    save_dataset(tmp_path / "d.npz", data)
    loaded = load_dataset(tmp_path / "d.npz", VDP)
    assert loaded.digest == data.digest
    np.testing.assert_array_equal(loaded.xdot, data.xdot)
    # a user's own npz (only x, u, xdot, float32) is accepted and widened to float64
    np.savez(tmp_path / "user.npz", x=data.x.astype(np.float32), u=data.u.astype(np.float32),
             xdot=data.xdot.astype(np.float32))
    user = load_dataset(str(tmp_path / "user.npz"), VDP)
    assert user.x.dtype == np.float64
    np.testing.assert_allclose(user.x, data.x, rtol=1e-6)


def _write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(repr(float(v)) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def test_csv_round_trip(tmp_path):
    data = sample_dataset(VDP, 120, seed=1)
    _write_csv(tmp_path / "d.csv", ["x0", "x1", "u0", "xdot0", "xdot1"],
               np.hstack([data.x, data.u, data.xdot]))
    loaded = load_dataset(tmp_path / "d.csv", VDP)
    assert loaded.digest == data.digest  # repr(float) round-trips float64 exactly
    # columns are found by name, not by position
    _write_csv(tmp_path / "shuffled.csv", ["xdot0", "u0", "x0", "xdot1", "x1"],
               np.stack([data.xdot[:, 0], data.u[:, 0], data.x[:, 0], data.xdot[:, 1], data.x[:, 1]], -1))
    shuffled = load_dataset(tmp_path / "shuffled.csv", VDP)
    assert shuffled.digest == data.digest


def _expect_one_line_error(path, system=VDP, *fragments):
    with pytest.raises(InputError) as info:
        load_dataset(path, system)
    message = str(info.value)
    assert message and "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def _good_arrays(n=20, seed=0):
    data = sample_dataset(VDP, n, seed)
    return {"x": data.x.copy(), "u": data.u.copy(), "xdot": data.xdot.copy()}


def test_missing_file(tmp_path):
    _expect_one_line_error(tmp_path / "absent.npz", VDP, "absent.npz")


@pytest.mark.parametrize("suffix", [".txt", ".json", ".npy", ""])
def test_wrong_suffix(tmp_path, suffix):
    path = tmp_path / f"data{suffix}"
    np.save(tmp_path / "tmp.npy", np.zeros((3, 5)))
    path.write_bytes((tmp_path / "tmp.npy").read_bytes())
    _expect_one_line_error(path, VDP, ".npz")


def test_missing_arrays(tmp_path):
    arrays = _good_arrays()
    del arrays["xdot"]
    np.savez(tmp_path / "m.npz", **arrays)
    _expect_one_line_error(tmp_path / "m.npz", VDP, "xdot")


@pytest.mark.parametrize("change", [
    lambda a: a.update(x=np.hstack([a["x"], a["x"][:, :1]])),         # 3 state columns
    lambda a: a.update(u=np.hstack([a["u"], a["u"]])),                  # 2 control columns
    lambda a: a.update(xdot=a["xdot"][:, :1]),                          # 1 xdot column
    lambda a: a.update(x=a["x"][:, 0]),                                 # 1-D x
    lambda a: a.update(u=a["u"][:, :, None]),                           # 3-D u
])
def test_wrong_dimensions(tmp_path, change):
    arrays = _good_arrays()
    change(arrays)
    np.savez(tmp_path / "w.npz", **arrays)
    _expect_one_line_error(tmp_path / "w.npz")


@pytest.mark.parametrize("name", ["x", "u", "xdot"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_rows(tmp_path, name, bad):
    arrays = _good_arrays()
    arrays[name][7, 0] = bad
    arrays[name][11, -1] = bad
    np.savez(tmp_path / "n.npz", **arrays)
    message = _expect_one_line_error(tmp_path / "n.npz", VDP, name, "2 rows")
    assert "7" in message  # the first offending row is named


def test_nonfinite_in_csv(tmp_path):
    arrays = _good_arrays()
    table = np.hstack([arrays["x"], arrays["u"], arrays["xdot"]])
    table[3, 2] = math.nan
    _write_csv(tmp_path / "n.csv", ["x0", "x1", "u0", "xdot0", "xdot1"], table)
    _expect_one_line_error(tmp_path / "n.csv", VDP, "NaN")


def test_mismatched_lengths(tmp_path):
    arrays = _good_arrays()
    arrays["u"] = arrays["u"][:-3]
    np.savez(tmp_path / "l.npz", **arrays)
    _expect_one_line_error(tmp_path / "l.npz", VDP, "17", "20")


def test_too_few_samples(tmp_path):
    arrays = {k: v[:1] for k, v in _good_arrays().items()}
    np.savez(tmp_path / "one.npz", **arrays)
    _expect_one_line_error(tmp_path / "one.npz")


def test_non_numeric_csv(tmp_path):
    (tmp_path / "t.csv").write_text("x0,x1,u0,xdot0,xdot1\n0.1,0.2,0.3,0.4,0.5\n0.1,abc,0.3,0.4,0.5\n")
    _expect_one_line_error(tmp_path / "t.csv", VDP, "abc")


@pytest.mark.parametrize("text", [
    "a,b,c,d,e\n1,2,3,4,5\n1,2,3,4,5\n",            # no x/u/xdot columns
    "x0,x1,u0,xdot0,xdot1,extra\n1,2,3,4,5,6\n",  # a foreign column
    "x0,x1,u0,xdot0,xdot1\n",                      # header only
    "",                                            # empty
])
def test_bad_csv_layout(tmp_path, text):
    (tmp_path / "h.csv").write_text(text)
    _expect_one_line_error(tmp_path / "h.csv")


def test_ragged_csv(tmp_path):
    (tmp_path / "r.csv").write_text("x0,x1,u0,xdot0,xdot1\n1,2,3,4,5\n1,2,3\n")
    message = _expect_one_line_error(tmp_path / "r.csv")
    assert "line 3 has 3 values" in message


def test_numbered_csv_columns_are_read_by_their_numbers(tmp_path):
    """Columns named x1, x0 (a spreadsheet's reordering) are read as x0, x1, not in header order;
    numbers with a gap or a repeat are refused; unnumbered names keep the header's order."""
    (tmp_path / "o.csv").write_text("xdot1,x1,u0,x0,xdot0\n5,2,3,1,4\n9,7,8,6,0\n")
    data = load_dataset(tmp_path / "o.csv", get_system("vanderpol"))
    np.testing.assert_array_equal(data.x, [[1.0, 2.0], [6.0, 7.0]])
    np.testing.assert_array_equal(data.xdot, [[4.0, 5.0], [0.0, 9.0]])
    (tmp_path / "g.csv").write_text("x0,x2,u0,xdot0,xdot1\n1,2,3,4,5\n")
    assert "without gap or repeat" in _expect_one_line_error(tmp_path / "g.csv")
    (tmp_path / "n.csv").write_text("x_b,x_a,u,xdot_b,xdot_a\n1,2,3,4,5\n6,7,8,9,0\n")
    np.testing.assert_array_equal(load_dataset(tmp_path / "n.csv", get_system("vanderpol")).x, [[1.0, 2.0], [6.0, 7.0]])


def test_binary_csv(tmp_path):
    (tmp_path / "b.csv").write_bytes(b"\xff\xfe\x00\x81garbage")
    _expect_one_line_error(tmp_path / "b.csv")


class _WouldRunCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))  # unpickling would create the marker file


def test_npz_with_object_array_is_rejected_without_unpickling(tmp_path):
    marker = tmp_path / "MARKER"
    arrays = _good_arrays()
    arrays["x"] = arrays["x"].astype(object)
    arrays["x"][0, 0] = _WouldRunCode(marker)
    np.savez(tmp_path / "o.npz", **arrays)
    _expect_one_line_error(tmp_path / "o.npz")
    assert not marker.exists()
    # numpy's pickle path would have run it: the check is not vacuous
    np.load(tmp_path / "o.npz", allow_pickle=True)["x"]
    assert marker.exists()


def test_text_file_named_npz(tmp_path):
    (tmp_path / "t.npz").write_text("x,u,xdot\n1,2,3\n")
    _expect_one_line_error(tmp_path / "t.npz")


def test_empty_npz(tmp_path):
    (tmp_path / "e.npz").write_bytes(b"")
    _expect_one_line_error(tmp_path / "e.npz")


def test_truncated_npz(tmp_path):
    np.savez(tmp_path / "full.npz", **_good_arrays(200))
    raw = (tmp_path / "full.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    _expect_one_line_error(tmp_path / "cut.npz")


def test_npz_with_a_corrupt_member(tmp_path):
    # a valid zip whose member is not an .npy array
    with zipfile.ZipFile(tmp_path / "z.npz", "w") as archive:
        archive.writestr("x.npy", b"not an npy header")
    _expect_one_line_error(tmp_path / "z.npz")


def test_npy_content_named_npz(tmp_path):
    with open(tmp_path / "a.npz", "wb") as handle:
        np.save(handle, np.zeros((4, 5)))
    _expect_one_line_error(tmp_path / "a.npz")


# --- what a first user met (issue 27, item 8) ----------------------------------------------------
@pytest.mark.parametrize("header, columns", [(["x0", "x1", "u0"], [0, 1, 2]),              # no xdot at all
                                             (["x0", "x1", "u0", "xdot0"], [0, 1, 2, 3])])  # one of two
def test_missing_xdot_columns_are_named_missing(tmp_path, header, columns):
    arrays = _good_arrays()
    table = np.hstack([arrays["x"], arrays["u"], arrays["xdot"]])[:, columns]
    _write_csv(tmp_path / "d.csv", header, table)
    message = _expect_one_line_error(tmp_path / "d.csv", VDP, "xdot columns are missing")
    assert "xdot1" in message


def test_missing_xdot_array_component_is_named_missing(tmp_path):
    arrays = _good_arrays()
    arrays["xdot"] = arrays["xdot"][:, :1]
    np.savez(tmp_path / "d.npz", **arrays)
    _expect_one_line_error(tmp_path / "d.npz", VDP, "xdot columns are missing")


def test_the_first_nonfinite_row_says_rows_count_from_0(tmp_path):
    arrays = _good_arrays()
    table = np.hstack([arrays["x"], arrays["u"], arrays["xdot"]])
    table[5, 0] = math.nan
    _write_csv(tmp_path / "n.csv", ["x0", "x1", "u0", "xdot0", "xdot1"], table)
    message = _expect_one_line_error(tmp_path / "n.csv", VDP, "row 5, counting data rows from 0")
    assert "line 7 of the CSV file" in message  # after the header, 1-based


def test_labels_beyond_rounding_of_the_formula_are_named():
    import coils
    from coils.data import Dataset, label_mismatch, labels_beyond_rounding

    system = coils.get_system("vanderpol")
    data = coils.sample_dataset(system, 200, 0)
    assert labels_beyond_rounding(data, system) is None and label_mismatch(data, system)[0] <= 1e-12
    shifted = data.xdot.copy()
    shifted[17] += (0.0, 0.5)
    why = labels_beyond_rounding(Dataset(data.x, data.u, shifted, "shifted"), system)
    assert why.startswith("the labels differ from system vanderpol's formula by up to 0.5 (sample 17)")
    rounded = Dataset(data.x, data.u, data.xdot * (1 + 1e-13), "rounded")  # rounding, not another plant
    assert labels_beyond_rounding(rounded, system) is None
    black_box = coils.System(name="bb", formula="xdot = -x", x_lb=(-1, -1), x_ub=(1, 1), u_lim=(1.0,),
                             torch_f=lambda x, u: -x)
    assert label_mismatch(data, black_box) is None  # no formula to compare with
