"""Replay a grid certificate's proof without trusting the prover.

What a passed ``grid`` check claims (docs/design.md section 6): with c its level and B the
closed excluded ball, every true trajectory starting in the origin's component of {V <= c}
stays in it and reaches B. That holds if (1) B lies strictly inside X; (2) the cells cover X;
(3) V < c on every cell that meets B; (4) on every cell not inside B, either V > c or the true
Vdot < 0; (5) V > c on every cell that touches the boundary of X. The checker takes only the
cells' boxes from the proof file and the level, the radius and the system from the certificate
(every hash checked first), and establishes (1)-(5) in its own arithmetic, splitting a box in
2^n wherever its enclosures are too wide to decide, up to a budget. Nothing the prover computed
is used as a bound.

The certified set's share of X is replayed too (:func:`share_replayed`): the cells on which
its own enclosure of V proves V <= c throughout (halving those it cannot decide, round after
round, until the share reaches the certificate's or a depth is spent), connected to the cells
that meet B through such cells, lie in the origin's component of {V <= c}; their volume over
X's, exact, is a lower bound of its share, and the certificate's lower bounds of it (the
check's and the claim's) must not exceed it.
"""
from __future__ import annotations

import decimal
import hashlib
import io
import json
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from checker import _tiling
from checker._model import Model
from coils.systems import label_noise_record

#: Boxes the checker may evaluate in all, and how often one cell may be halved per dimension.
#: The depth must reach boxes narrower than the smooth ReLU's corner (d = 0.005) over V's hidden
#: weights, where the natural enclosure of gradV starts to shrink: the bundled pendulum's
#: data-only proof (a stated L_f of 33.22 times a sample's distance) left 855 boxes undecided
#: after 8 halvings (rejected); 11 decide them all (478,962 boxes in all, 65 s).
MAX_BOXES = 4_000_000
MAX_DEPTH = 12
#: How often a cell whose enclosure of V straddles c is halved (per dimension) before it is left
#: out of the replayed share (leaving a cell out only lowers a lower bound).
SHARE_DEPTH = 6
_BATCH = 20_000


class Rejected(Exception):
    """The proof does not establish the certificate's claim (one line: why)."""


@dataclass
class Replay:
    """The outcome: the claim replayed, the cells and boxes it took, the certified set's share of
    X replayed (a lower bound, exact; region proofs), or the reasons it failed."""

    claim: str = ""
    cells: int = 0
    boxes: int = 0
    share: Fraction | None = None
    failures: list[str] = field(default_factory=list)

    @property
    def accepted(self) -> bool:
        return not self.failures


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _system_record(system) -> dict:
    """What the certificate records of the system and the checker compares: its formula text and
    whether f is given by one, its domain, and what its user states (the bounds a local-data
    proof rests on)."""
    return {"formula": system.formula, "parameters": dict(system.params), "x_lb": list(system.x_lb),
            "x_ub": list(system.x_ub), "u_lim": list(system.u_lim), "sound_bounds_of_f": system.rhs is not None,
            "stated_lipschitz_bound": system.lipschitz_bound,
            "stated_local_lipschitz": system.local_lipschitz is not None,
            "stated_label_noise": label_noise_record(system)}


def load_inputs(certificate_path: Path, model_path: Path, system) -> tuple[dict, Model, dict]:
    """The certificate, the model and the model file's payload; the model file and the system
    checked against the certificate's records."""
    certificate = json.loads(certificate_path.read_text())
    if _sha256(model_path) != certificate["model"].get("sha256"):
        raise Rejected(f"{model_path.name} is not the model file of the certificate (SHA-256 differs)")
    given = _system_record(system)
    recorded = {key: certificate["system"].get(key) for key in given}
    if recorded != given:
        differ = list(dict.fromkeys({"x_lb": "X", "x_ub": "X"}.get(key, key) for key in recorded
                                    if recorded[key] != given[key]))
        raise Rejected(f"the system is not the one the certificate is about (what differs: {', '.join(differ)})")
    payload = torch.load(io.BytesIO(model_path.read_bytes()), map_location="cpu", weights_only=True)
    model = Model.from_payload(payload)
    if model.u_lim.shape != (len(system.u_lim),) or not np.array_equal(model.u_lim, np.asarray(system.u_lim, dtype=np.float64)):
        raise Rejected(f"the model's controller is saturated at {model.u_lim.tolist()}, not at the system's u_lim "
                       f"{list(system.u_lim)}: u* may leave U, where nothing is known of f")
    return certificate, model, payload


def proof_bytes(certificate: dict, certificate_path: Path, check: str, suffix: str,
                passed: tuple[str, ...] = ("pass",)) -> bytes:
    """The proof file ``NAME.CHECK.SUFFIX`` beside the certificate, of the check ``check`` passed
    (its status one of ``passed``), whose details hash it (SHA-256)."""
    found = (certificate.get("checks") or {}).get(check)
    if not found or found.get("status") not in passed:
        raise Rejected(f"the certificate holds no passed {check} check: there is no claim to replay")
    path = certificate_path.with_name(f"{certificate_path.stem}.{check}.{suffix}")
    if not path.is_file():
        raise Rejected(f"the proof file {path.name} is missing")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != (found["details"].get("proof") or {}).get("sha256"):
        raise Rejected(f"{path.name} is not the proof the certificate hashes (SHA-256 differs)")
    return data


def covers(lo: np.ndarray, hi: np.ndarray, x_lb: np.ndarray, x_ub: np.ndarray) -> str | None:
    """None if the boxes tile X (inside it, interiors pairwise disjoint, volumes summing exactly
    to X's: then their union is X), else why not. The last two are decided, exactly, on the
    boxes after :func:`checker._tiling.merged` (which tile X exactly when the proof's do)."""
    if not (np.all(lo >= x_lb) and np.all(hi <= x_ub) and np.all(lo < hi)):
        return "a cell lies outside X or is empty"
    lo, hi = _tiling.merged(lo, hi)
    if _tiling.overlap(lo, hi):
        return "two cells overlap"
    if _tiling.volume(lo, hi) != _tiling.volume(x_lb[None], x_ub[None]):
        return "the cells do not cover X (their volumes do not add up to X's)"
    return None


def meets_ball(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """Boxes that may meet the closed ball ``||x|| <= radius`` (decided with slack: never missed)."""
    near = np.clip(0.0, lo, hi)
    return np.sqrt((near**2).sum(1)) * (1 - 1e-12) <= radius


def inside_ball(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """Boxes that surely lie in the open ball ``||x|| < radius``."""
    far = np.maximum(np.abs(lo), np.abs(hi))
    return np.sqrt((far**2).sum(1)) * (1 + 1e-12) < radius


def region_decided(value, vdot_lo: np.ndarray, vdot_hi: np.ndarray, lo, hi, level, radius, x_lb, x_ub) -> np.ndarray:
    """Boxes on which (3)-(5) of the module docstring hold, from enclosures of V (``value``) and
    bounds of the true Vdot (``vdot_lo`` <= Vdot <= ``vdot_hi``; -inf where only an upper bound
    is known) over them.

    Raises :class:`Rejected` where the enclosures refute the claim: V <= c throughout a box that
    touches the boundary of X, or Vdot >= 0 throughout a box outside the ball where V <= c.
    """
    meets, inside = meets_ball(lo, hi, radius), inside_ball(lo, hi, radius)
    boundary = np.any((lo <= x_lb) | (hi >= x_ub), axis=1)
    above = value.lo > level
    below = value.hi <= level
    refuted = (boundary & below) | (~meets & below & (vdot_lo >= 0))
    if refuted.any():
        k = int(np.argmax(refuted))
        raise Rejected(f"refuted on the box {lo[k].tolist()} - {hi[k].tolist()}: "
                       + ("V <= c on the boundary of X" if boundary[k] and below[k] else "Vdot >= 0 where V <= c"))
    ok = ~meets | (value.hi < level)
    ok &= inside | above | (vdot_hi < 0)
    ok &= ~boundary | above
    return ok


def _decided(model: Model, system, lo, hi, level, radius, x_lb, x_ub) -> np.ndarray:
    """:func:`region_decided` with V and the true Vdot enclosed from the model and f's formula."""
    value, vdot = model.true_decrease(system, lo, hi)
    return region_decided(value, vdot.lo, vdot.hi, lo, hi, level, radius, x_lb, x_ub)


def split(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each box halved in every dimension (2^n boxes)."""
    mid = 0.5 * (lo + hi)
    n = lo.shape[1]
    corners = np.array(np.meshgrid(*[[0, 1]] * n, indexing="ij")).reshape(n, -1).T
    new_lo = np.where(corners[None] == 0, lo[:, None], mid[:, None]).reshape(-1, n)
    new_hi = np.where(corners[None] == 0, mid[:, None], hi[:, None]).reshape(-1, n)
    return new_lo, new_hi


def settle(lo: np.ndarray, hi: np.ndarray, decided, result: Replay, progress, tags: np.ndarray | None = None) -> None:
    """Decide every box with ``decided(lo, hi, tags) -> bool array`` (which raises :class:`Rejected`
    where the claim is refuted), splitting the undecided ones in 2^n, up to the budget (else
    :class:`Rejected`); each part keeps its box's tag (``tags``, one per box, or None). A box whose
    enclosure meets a pole or loses its meaning is undecided."""
    n, depth = lo.shape[1], 0
    tags = np.zeros(len(lo), dtype=np.int64) if tags is None else np.asarray(tags)
    while len(lo):
        open_lo, open_hi, open_tags = [], [], []
        for start in range(0, len(lo), _BATCH):
            a, b, t = lo[start:start + _BATCH], hi[start:start + _BATCH], tags[start:start + _BATCH]
            try:
                ok = decided(a, b, t)
            except ArithmeticError:
                ok = np.zeros(len(a), dtype=bool)
            open_lo.append(a[~ok])
            open_hi.append(b[~ok])
            open_tags.append(t[~ok])
            result.boxes += len(a)
            progress(result.boxes)
        lo, hi, tags = np.concatenate(open_lo), np.concatenate(open_hi), np.concatenate(open_tags)
        depth += 1
        if len(lo) and (depth > MAX_DEPTH or result.boxes + len(lo) * 2**n > MAX_BOXES):
            centre = 0.5 * (lo[0] + hi[0])
            raise Rejected(f"{len(lo)} boxes left undecided (budget of {MAX_BOXES} boxes or {MAX_DEPTH} "
                           f"halvings spent), the first around {centre.tolist()}")
        if len(lo):
            lo, hi = split(lo, hi)
            tags = np.repeat(tags, 2**n)


def region_proof(certificate: dict, certificate_path: Path, check: str, system,
                 passed: tuple[str, ...] = ("pass",)) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The cells of the region check ``check``'s proof file (``NAME.CHECK.proof.npy``), tested to
    tile X, its rows, and the level and excluded radius of its certificate entry (the ball
    tested to lie strictly inside X): ``(lo, hi, rows, level, radius)``."""
    proof = proof_bytes(certificate, certificate_path, check, "proof.npy", passed)
    try:
        rows = np.load(io.BytesIO(proof), allow_pickle=False)
    except (ValueError, OSError, EOFError):
        raise Rejected(f"the {check} proof file is not a float array") from None
    terms = certificate["checks"][check].get("terms") or {}
    try:
        level, radius = float(terms["level"]["value"]), float(terms["excluded_radius"]["value"])
    except (KeyError, TypeError, ValueError):
        raise Rejected(f"the certificate's {check} level or excluded radius is not a number") from None
    x_lb, x_ub = np.asarray(system.x_lb, dtype=np.float64), np.asarray(system.x_ub, dtype=np.float64)
    n = len(x_lb)
    if not (np.all(x_lb < -radius) and np.all(x_ub > radius)):
        raise Rejected("the excluded ball is not strictly inside X")
    if rows.ndim != 2 or rows.shape[1] < 2 * n or rows.dtype != np.float64:
        raise Rejected(f"the {check} proof file does not hold {2 * n} float corners per cell")
    lo, hi = np.ascontiguousarray(rows[:, :n]), np.ascontiguousarray(rows[:, n:2 * n])
    why = covers(lo, hi, x_lb, x_ub)
    if why:
        raise Rejected(why)
    return lo, hi, rows, level, radius


def percent_down(share: Fraction) -> str:
    """``100 share`` rounded down to 4 significant digits, with "%"."""
    quotient = decimal.Context(prec=4, rounding=decimal.ROUND_FLOOR).divide(100 * share.numerator, share.denominator)
    return f"{quotient:f}%"


def wholly_below(model: Model, lo: np.ndarray, hi: np.ndarray, level: float, result: Replay, progress):
    """The boxes proven to lie in {V <= ``level``} by the checker's enclosure of V, round after
    round (a generator of masks, each one containing the one before): a box whose enclosure
    straddles the level (or whose batch stops the arithmetic) is halved in 2^n and counts once
    every part is proven below; a part proven above it leaves the box out. At most
    :data:`SHARE_DEPTH` halvings, within the budget of boxes."""
    below = np.ones(len(lo), dtype=bool)  # not yet refuted
    tags = np.arange(len(lo))
    n = lo.shape[1]
    for depth in range(SHARE_DEPTH + 1):
        value_lo, value_hi = np.full(len(lo), -np.inf), np.full(len(lo), np.inf)  # undecided
        for start in range(0, len(lo), _BATCH):
            part = slice(start, start + _BATCH)
            try:
                value = model.lyapunov(lo[part], hi[part])[0]
                value_lo[part], value_hi[part] = value.lo, value.hi
            except ArithmeticError:  # as in settle: the batch stays undecided
                pass
            result.boxes += len(lo[part])
            progress(result.boxes)
        below[tags[~(value_lo <= level)]] = False  # a part above the level (or a NaN bound)
        straddle = ~(value_hi <= level) & below[tags]
        pending = np.zeros(len(below), dtype=bool)
        pending[tags[straddle]] = True
        yield below & ~pending
        if not straddle.any() or depth == SHARE_DEPTH or result.boxes + int(straddle.sum()) * 2**n > MAX_BOXES:
            return
        lo, hi = split(lo[straddle], hi[straddle])
        tags = np.repeat(tags[straddle], 2**n)


def connected_to(lo: np.ndarray, hi: np.ndarray, selected: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """The selected boxes joined to a selected seed box by a chain of selected boxes, each
    sharing a point with the next (:func:`checker._tiling.touching_pairs`)."""
    chosen = np.flatnonzero(selected)
    joined = np.zeros(len(lo), dtype=bool)
    if chosen.size:
        pairs = _tiling.touching_pairs(lo[chosen], hi[chosen])
        edges = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(chosen),) * 2)
        label = connected_components(edges, directed=False)[1]
        joined[chosen] = np.isin(label, label[seeds[chosen]])
    return joined


#: The region checks, whose proofs a claim rests on.
REGION_CHECKS = ("grid", "local_data")


def claim_checks(claim: dict) -> list[str]:
    """The checks a certificate's claim names (none where it names none); :class:`Rejected` where
    they are not a list of names."""
    checks = claim.get("checks")
    if checks is None:
        return []
    if not isinstance(checks, list) or not all(isinstance(name, str) for name in checks):
        raise Rejected("the certificate's claim does not name its checks as a list of check names")
    return checks


def claim_region(claim: dict) -> str:
    """The region check whose proof is replayed for the claim, whatever else it names: the
    ``local_data`` check where it is the first region check the claim names, else ``grid``."""
    regions = [name for name in claim_checks(claim) if name in REGION_CHECKS]
    return "local_data" if regions[:1] == ["local_data"] else "grid"


def exact_number(value) -> Fraction | None:
    """A JSON number of a certificate as a fraction (an integer exactly, a float as the float64 it
    reads as); None for anything else (a string, a boolean, null) or a number that is not finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return Fraction(value)
    except (ValueError, OverflowError):  # nan, inf
        return None


def _entry(document, *keys):
    """``document[keys[0]][keys[1]]...``, None where a key is missing or a level is no object."""
    for key in keys:
        document = document.get(key) if isinstance(document, dict) else None
    return document


def _stated_shares(certificate: dict, check: str) -> list[tuple[str, Fraction]]:
    """The certificate's lower bounds of the share of X of the set the region check ``check``
    certifies: its term and, where the certificate states a claim whose region proof is this one
    (:func:`claim_region`), the claim's; :class:`Rejected` where one is not a number."""
    claim = _entry(certificate, "claim")
    stated = [("the check's", _entry(certificate, "checks", check, "terms", "certified_area_fraction_lower", "value"))]
    if isinstance(claim, dict) and claim_region(claim) == check:
        stated.append(("the claim's", claim.get("area_fraction_lower")))
    shares = [(whose, exact_number(value)) for whose, value in stated]
    for whose, share in shares:
        if share is None:
            raise Rejected(f"{whose} lower bound of the certified set's share of X is not a finite number")
    return shares


def share_replayed(certificate: dict, check: str, model: Model, lo: np.ndarray, hi: np.ndarray, level: float,
                   radius: float, system, result: Replay, progress) -> Fraction:
    """A lower bound, exact, of the share of X in the origin's component of {V <= c} (module
    docstring), from the cells :func:`wholly_below` proves, round after round until it reaches
    the certificate's lower bounds of it (:func:`_stated_shares`), which must not exceed it."""
    stated = _stated_shares(certificate, check)
    seeds = meets_ball(lo, hi, radius)
    x_lb, x_ub = np.asarray(system.x_lb, dtype=np.float64), np.asarray(system.x_ub, dtype=np.float64)
    whole = _tiling.volume(x_lb[None], x_ub[None])
    share = Fraction(0)
    for below in wholly_below(model, lo, hi, level, result, progress):
        inside = connected_to(lo, hi, below, seeds)
        share = Fraction(_tiling.volume(lo[inside], hi[inside]) if inside.any() else 0, whole)
        if all(value <= share for _, value in stated):
            return share
    whose, value = next((whose, value) for whose, value in stated if value > share)
    written = repr(float(value)) if abs(value) < 2**1000 else f"about 10^{len(str(abs(value.numerator))) - 1}"
    raise Rejected(f"{whose} lower bound of the certified set's share of X, {written}, is not proven: the "
                   f"checker's bounds prove at least {percent_down(share)} of X")


def region_claim(level: float, radius: float, share: Fraction) -> str:
    """The claim a replayed region proof establishes, in the checker's words."""
    return (f"every true trajectory starting in {{V <= {level!r}}} (the component of the origin, at least "
            f"{percent_down(share)} of X) stays in it and reaches the ball ||x|| <= {radius!r}")


def replay(certificate_path: str | Path, model_path: str | Path, system, progress=lambda boxes: None) -> Replay:
    """Replay the grid proof beside ``certificate_path`` (module docstring)."""
    result = Replay()
    try:
        certificate, model, _ = load_inputs(Path(certificate_path), Path(model_path), system)
        if system.rhs is None:
            raise Rejected("the grid proof bounds the true Vdot from f's formula, and the system has none")
        lo, hi, _, level, radius = region_proof(certificate, Path(certificate_path), "grid", system)
        x_lb, x_ub = np.asarray(system.x_lb, dtype=np.float64), np.asarray(system.x_ub, dtype=np.float64)
        result.cells = len(lo)
        settle(lo, hi, lambda a, b, _: _decided(model, system, a, b, level, radius, x_lb, x_ub), result, progress)
        result.share = share_replayed(certificate, "grid", model, lo, hi, level, radius, system, result, progress)
    except Rejected as exc:
        result.failures.append(str(exc))
        return result
    result.claim = region_claim(level, radius, result.share)
    return result
