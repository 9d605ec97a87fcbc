"""The checks, one module each, and the registry they register with (:mod:`verify.checks._registry`).

Importing this package registers the bundled checks in their order: ``model``, ``networks``,
``theorem2``, ``grid``, ``stability``, ``local_data``.
"""
# isort: off  (the order of registration is the order of certificates and reports)
from verify.checks import _model  # noqa: F401
from verify.checks import _networks  # noqa: F401
from verify.checks import _theorem2  # noqa: F401
from verify.checks import _grid  # noqa: F401
from verify.checks import _stability  # noqa: F401
from verify.checks import _local_data  # noqa: F401
# isort: on
from verify.checks._registry import (
    CheckContext as CheckContext,
    CheckDefinition as CheckDefinition,
    Claims as Claims,
    Region as Region,
    claim_of as claim_of,
    claim_regions as claim_regions,
    definition as definition,
    label as label,
    names as names,
    region_checks as region_checks,
    stability_basis as stability_basis,
    register as register,
    registered as registered,
    unregister as unregister,
)
