"""Certificate-guided refinement (``coils-refine``): a workflow above :mod:`coils` and :mod:`verify`.

A round is planned (:mod:`._plan`: fine-tune or reshape V, where to sample), its samples
collected (:mod:`._collect`), the model updated (:mod:`._update`), and the round verified and
recorded (:mod:`._record`); :func:`refine` runs the rounds (:mod:`._refine`).
"""
from workflows.refine._plan import RefineSettings as RefineSettings, guiding_checks as guiding_checks
from workflows.refine._refine import refine as refine
