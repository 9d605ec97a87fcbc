"""The ``networks`` check: Lipschitz constants of g_f, g_u and g_V, global and on the domain.

For each network: LipSDP-Neuron (Fazlyab et al. 2019), certified from the solver's multipliers;
the branch-and-bound bound of the Jacobian norm over its input domain (X x U for g_f, X for g_u
and g_V), which for 2-3 inputs is far tighter; the product of spectral norms (naive baseline);
and the largest sampled Jacobian norm (a lower estimate). ``tightest`` is the smaller sound one.
A LipSDP solver failure makes the check inconclusive.
"""
from __future__ import annotations

import time

import numpy as np

from coils.systems import System
from verify.bounds._domain_lipschitz import domain_lipschitz_bound
from verify.arithmetic._extract import ModelSpec
from verify.bounds._lipsdp import lipsdp_bound, spectral_product_bound
from coils.systems import xu_box
from verify.certificate._result import Check, Term, Verdict
from verify.checks._registry import CheckContext, CheckDefinition, Claims, register


NAME = "networks"
#: The networks of the general and of the control-affine variant.
NETWORKS = ("g_v", "g_u", "g_f", "g_f1", "g_f2")
#: What each of a network's terms is (term name = network + suffix).
SUFFIXES = {"_lipsdp": "LipSDP-Neuron bound of the Lipschitz constant",
            "_lipsdp_solver_value": "the solver's unchecked value",
            "_domain": "bound of the Jacobian norm on the network's input domain",
            "_spectral_product": "product of spectral norms (naive)",
            "_sampled": "largest sampled Jacobian norm", "_tightest": "smallest sound bound"}
TERMS = {f"{net}{suffix}": f"{net}: {text}" for net in NETWORKS for suffix, text in SUFFIXES.items()}


def _solver(name: str):
    return None if name == "auto" else name


def network_check(spec: ModelSpec, system: System, settings, deadline=None, stage=lambda name: None) -> Check:
    start = time.perf_counter()
    x_box = (np.asarray(system.x_lb), np.asarray(system.x_ub))
    networks = {"g_v": (spec.g_v, x_box)}
    if spec.g_u is not None:
        networks["g_u"] = (spec.g_u, x_box)
        networks["g_f"] = (spec.g_f, xu_box(system))
    else:
        networks["g_f1"] = (spec.g_f1, x_box)
        networks["g_f2"] = (spec.g_f2, x_box)
    terms, details, statuses = {}, {}, []
    for name, (net, (lo, hi)) in networks.items():
        stage(f"LipSDP and domain bound of {name}")
        sdp = lipsdp_bound(net, solver=_solver(settings.lipsdp_solver))
        remaining = np.inf if deadline is None else max(1.0, deadline - time.monotonic())
        domain = domain_lipschitz_bound(net, lo, hi, rel_tol=settings.lipschitz_rel_tol,
                                        max_boxes=settings.network_max_boxes, max_seconds=remaining)
        product = spectral_product_bound(net)
        sound = [v for v in (sdp.value, domain.upper, product.value) if v is not None]
        statuses.append("pass" if sdp.status == "certified" else "inconclusive")
        terms[f"{name}_lipsdp"] = Term(sdp.value, "upper_bound" if sdp.value is not None else "estimate",
                                       f"{sdp.method}, solver {sdp.solver}" + (f": {sdp.message}" if sdp.message else ""))
        terms[f"{name}_lipsdp_solver_value"] = Term(sdp.solver_value, "estimate", "sqrt of the solver's rho (unchecked)")
        terms[f"{name}_domain"] = Term(domain.upper, "upper_bound",
                                       f"{domain.method}; {domain.boxes} boxes, "
                                       + ("converged" if domain.converged else "budget spent"))
        terms[f"{name}_spectral_product"] = Term(product.value, "upper_bound", product.method)
        terms[f"{name}_sampled"] = Term(domain.lower_estimate, "estimate", "largest sampled Jacobian norm")
        terms[f"{name}_tightest"] = Term(min(sound), "upper_bound", "smallest of the sound bounds above")
        details[name] = {"lipsdp_status": sdp.status, "domain_converged": bool(domain.converged)}
    status = "pass" if all(s == "pass" for s in statuses) else "inconclusive"
    summary = ("network Lipschitz bounds certified" if status == "pass" else
               "a LipSDP solve failed or could not be certified: its bound is missing (inconclusive)")
    return Check(NAME, status, terms, summary, details, time.perf_counter() - start)


def _run(context: CheckContext) -> Check:
    return network_check(context.spec, context.system, context.settings, context.deadline, context.stage)


def _claims(certificate, check: Check) -> Claims:
    if check.status == Verdict.PASS:
        return Claims(proven=("The Lipschitz constants of the networks are bounded soundly (LipSDP-Neuron re-certified "
                              "from the solver's multipliers, and bounds on the input domain); see the table.",))
    return Claims(not_proven=(f"Network Lipschitz bounds ({check.status.value}): {check.summary}.",))


DEFINITION = register(CheckDefinition(name=NAME, title="Network Lipschitz bounds", run=_run, terms=TERMS,
                                      claims=_claims, cost=50.0))
