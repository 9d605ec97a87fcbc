"""Verified arithmetic: intervals with outward rounding, jets and centred forms, the rigorous
positive-definiteness test (Rump 2006), partitions of boxes, and float64 copies of the networks
(:class:`ModelSpec`). Modules are private; import from their modules where a name is not here."""
from verify.arithmetic._extract import ModelSpec as ModelSpec, model_spec as model_spec
from verify.arithmetic._interval import Interval as Interval, Jet as Jet
