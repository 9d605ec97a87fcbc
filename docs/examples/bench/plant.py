"""The plant as the lab knows it: X, U and two stated bounds, no equations (docs/measurement-loop.md).

``rig.py`` stands in for the bench that measures it; nothing of what is inside the rig is told
to the toolkit.
"""
from coils import System

PLANT = System(
    name="bench_oscillator",
    formula="unknown: known only through measurements on the bench",
    x_lb=(-1.3, -1.3), x_ub=(1.3, 1.3), u_lim=(5.0,),
    lipschitz_bound=4.6,  # stated: ||f(z) - f(z')|| <= 4.6 ||z - z'|| for z, z' in X x U
    label_noise=1e-3,     # stated: every measured xdot lies within 1e-3 of the true one
    state_names=("z", "zdot"),
)
