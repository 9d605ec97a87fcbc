"""docs/checks.md states each term's kind; the code must produce no other.

The term tables of docs/checks.md are parsed (a kind cell names one or more of
:data:`verify.certificate._result.KINDS`, or refers to another check's row: "as in theorem2");
every check then runs on the closed form of conftest (V = 0.5 ||x||^2, f = -x: every check
reports every term but the grid check's two of a refutation, which a refuted case reports), its
simulation for 0.5 s instead of 10 (the real code, briefly).
The documented terms must be the registered ones, each reported on the closed form, and each
kind reported one that its row names.
"""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import pytest

import verify
import verify.checks._grid as grid_check_module
from conftest import SMALL, decay_system, dense_decay_data, zero_model
from verify.certificate._result import KINDS
from verify.checks._networks import NETWORKS

CHECKS_MD = Path(__file__).resolve().parents[2] / "docs" / "checks.md"

#: the networks table documents its terms as NAME_...: the closed form's networks
CLOSED_FORM_NETWORKS = ("g_f", "g_u", "g_v")


def documented_kinds(text: str, networks=CLOSED_FORM_NETWORKS) -> dict[str, dict[str, set[str]]]:
    """check -> term -> the kinds its row names, from the ``| term | kind |`` tables under each
    ``## `check``` heading (a row "as in CHECK" takes that check's row of the same term; a term
    NAME_... stands for one of each of ``networks``)."""
    tables: dict[str, dict[str, str]] = {}
    check, in_table = None, False
    for line in text.splitlines():
        heading = re.match(r"## `(\w+)`", line)
        check = heading.group(1) if heading else check
        in_table = line.startswith("| term | kind |") or (in_table and line.startswith("|"))
        row = re.match(r"\| `(\w+)` \| ([^|]+) \|", line)
        if check and in_table and row:
            tables.setdefault(check, {})[row.group(1)] = row.group(2)
    kinds: dict[str, dict[str, set[str]]] = {}
    for check, rows in tables.items():
        for term, cell in rows.items():
            other = re.fullmatch(r"\s*as in (\w+)\s*", cell)
            cell = tables[other.group(1)][term] if other else cell
            named = {kind for kind in KINDS if re.search(rf"\b{kind}\b", cell)}
            for name in ([term.replace("NAME", n) for n in networks] if term.startswith("NAME_") else [term]):
                kinds.setdefault(check, {})[name] = named
    return kinds


def test_the_table_parser_reads_kinds_and_references():
    text = ("## `a` - one\n\n| term | kind | meaning |\n|---|---|---|\n| `x` | upper_bound, or assumption | m |\n"
            "| `NAME_y` | exact | m |\n\n| field | meaning |\n|---|---|\n| `z` | m |\n\n## `b` - two\n\n| term | kind | meaning |\n|---|---|---|\n"
            "| `x` | as in a | m |\n")
    kinds = documented_kinds(text)
    assert kinds["a"]["x"] == kinds["b"]["x"] == {"upper_bound", "assumption"}
    assert kinds["a"]["g_f_y"] == {"exact"} and set(kinds["a"]) == {"x", "g_f_y", "g_u_y", "g_v_y"}


def test_docs_checks_md_documents_every_registered_term_and_no_other():
    documented = documented_kinds(CHECKS_MD.read_text(), NETWORKS)
    assert set(documented) == set(verify.checks.names())
    for check in verify.checks.registered():
        assert set(documented[check.name]) == set(check.terms), check.name


@pytest.fixture(scope="module")
def certificate():
    real = grid_check_module.simulated_basin
    brief = lambda *args, **kwargs: real(*args, **{**kwargs, "t_final": 0.5})
    settings = replace(SMALL, local_initial=16, local_max_cells=3000, excluded_fraction=0.2, grid_max_cells=2000,
                       network_max_boxes=200)
    system = decay_system()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid_check_module, "simulated_basin", brief)
        return verify.certify(zero_model(system), system, dense_decay_data(40), settings=settings)


@pytest.fixture(scope="module")
def refuted_grid():
    """The grid check where a counterexample lies below V on the excluded ball (the terms only a
    refutation reports): tests/verify/test_grid.py's non-radial V with a negated controller."""
    from grid_fixtures import random_cubic_system, refuted_model
    from verify.arithmetic._extract import model_spec

    system = random_cubic_system(3)
    model = refuted_model(system)
    check = grid_check_module.grid_check(model, model_spec(model), system, replace(SMALL, grid_max_cells=2000))
    assert check.status == "fail" and "counterexample_level" in check.terms
    return check


def test_every_reported_kind_is_one_that_docs_checks_md_names(certificate, refuted_grid):
    documented = documented_kinds(CHECKS_MD.read_text())
    reported = {(name, term): t.kind for name, check in certificate.checks.items() for term, t in check.terms.items()}
    reported |= {("grid", term): t.kind for term, t in refuted_grid.terms.items()
                 if ("grid", term) not in reported}
    assert set(documented) == set(certificate.checks)
    assert {(c, t) for c, terms in documented.items() for t in terms} == set(reported)
    wrong = {key: (kind, documented[key[0]][key[1]]) for key, kind in reported.items()
             if kind not in documented[key[0]][key[1]]}
    assert not wrong, f"reported kind, documented kinds: {wrong}"
