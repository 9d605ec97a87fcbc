"""Bundled systems against the equations of docs/design.md section 5, and loading of user systems."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from coils import BUNDLED, InputError, System, get_system

# ---------------------------------------------------------------------------------------------
# Expected values written from the DESIGN table with the math module, never via coils.


def vanderpol_by_hand(z, zd, u, mu=1.0):
    return [zd, u - z + mu * (1 - z**2) * zd]


def pendulum_by_hand(theta, thetad, u, m=0.15, g=9.81, l=0.5, b=0.1):
    return [thetad, (m * g * l * math.sin(theta) + u - b * thetad) / (m * l**2)]


def bicycle_by_hand(d_e, theta_e, u, v=6.0, L=1.0):
    return [v * math.sin(theta_e), v * math.tan(u) / L - v * math.cos(theta_e) / (1 - d_e)]


POINTS = [(0.5, -0.3, 1.2), (-1.1, 0.9, -4.0), (0.0, 0.0, 0.0), (1.3, 1.3, 5.0), (-0.2, 0.7, 0.3)]
CASES = [("vanderpol", vanderpol_by_hand), ("pendulum", pendulum_by_hand), ("bicycle", bicycle_by_hand)]


@pytest.mark.parametrize("name,by_hand", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_bundled_rhs_matches_design_formula(name, by_hand, dtype):
    system = get_system(name)
    x = torch.tensor([p[:2] for p in POINTS], dtype=dtype)
    u = torch.tensor([p[2:] for p in POINTS], dtype=dtype)
    xdot = system.f(x, u)
    assert xdot.dtype == dtype
    assert xdot.shape == (len(POINTS), 2)
    expected = torch.tensor([by_hand(*p) for p in POINTS], dtype=torch.float64)
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(xdot.double(), expected, **tol)


@settings(max_examples=60, deadline=None, database=None)
@given(data=st.data())
def test_bundled_rhs_at_random_points_of_X_times_U(data):
    name, by_hand = data.draw(st.sampled_from(CASES))
    system = get_system(name)
    x = [data.draw(st.floats(lo, hi)) for lo, hi in zip(system.x_lb, system.x_ub)]
    u = [data.draw(st.floats(-system.u_lim[0], system.u_lim[0]))]
    out = system.f(torch.tensor([x], dtype=torch.float64), torch.tensor([u], dtype=torch.float64))
    assert out[0].tolist() == pytest.approx(by_hand(*x, *u), rel=1e-12, abs=1e-12)


def test_literal_values_computed_by_hand():
    # vanderpol, x = (1, 2), u = 0: zddot = 0 - 1 + (1 - 1) * 2 = -1
    vdp = get_system("vanderpol").f(torch.tensor([[1.0, 2.0]]), torch.tensor([[0.0]]))
    torch.testing.assert_close(vdp, torch.tensor([[2.0, -1.0]]))
    # pendulum, theta = pi/2 at rest, u = 0: m g l / (m l^2) = g / l = 19.62
    pend = get_system("pendulum").f(torch.tensor([[math.pi / 2, 0.0]], dtype=torch.float64),
                                    torch.tensor([[0.0]], dtype=torch.float64))
    torch.testing.assert_close(pend, torch.tensor([[0.0, 19.62]], dtype=torch.float64))
    # pendulum, theta = 0, thetadot = 2, u = 1: (1 - 0.2) / 0.0375 = 64 / 3
    pend = get_system("pendulum").f(torch.tensor([[0.0, 2.0]], dtype=torch.float64),
                                    torch.tensor([[1.0]], dtype=torch.float64))
    torch.testing.assert_close(pend, torch.tensor([[2.0, 64.0 / 3.0]], dtype=torch.float64))
    # bicycle: the origin is an equilibrium for u = atan(L) = pi/4 (docs/design.md section 5 notes)
    bike = get_system("bicycle").f(torch.zeros(1, 2, dtype=torch.float64),
                                   torch.tensor([[math.pi / 4]], dtype=torch.float64))
    torch.testing.assert_close(bike, torch.zeros(1, 2, dtype=torch.float64), atol=1e-14, rtol=0)
    # bicycle, d_e = 0.5, theta_e = pi/6, u = 0: [6 * 1/2, -6 (sqrt(3)/2) / 0.5] = [3, -6 sqrt(3)]
    bike = get_system("bicycle").f(torch.tensor([[0.5, math.pi / 6]], dtype=torch.float64),
                                   torch.tensor([[0.0]], dtype=torch.float64))
    torch.testing.assert_close(bike, torch.tensor([[3.0, -6 * math.sqrt(3)]], dtype=torch.float64))


def test_vanderpol_origin_unstable_focus_with_zero_input():
    # docs/design.md section 5 note: with u = 0 the linearisation [[0, 1], [-1, mu]] has eigenvalues
    # (mu +- sqrt(mu^2 - 4)) / 2 = 0.5 +- i sqrt(3)/2: an unstable focus.
    system = get_system("vanderpol")
    x = torch.zeros(1, 2, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(
        lambda s: system.f(s, torch.zeros(1, 1, dtype=torch.float64)), x)[0, :, 0, :]
    eig = torch.linalg.eigvals(jac)
    torch.testing.assert_close(eig.real, torch.full((2,), 0.5, dtype=torch.float64))
    torch.testing.assert_close(eig.imag.abs(), torch.full((2,), math.sqrt(3) / 2, dtype=torch.float64))


@pytest.mark.parametrize("name,lb,ub,u_lim", [
    ("vanderpol", -1.3, 1.3, 5.0), ("pendulum", -4.0, 4.0, 5.0), ("bicycle", -0.8, 0.8, 0.4 * math.pi)])
def test_bundled_domains_are_design_table(name, lb, ub, u_lim):
    system = get_system(name)
    assert system.name == name
    assert system.x_lb == (lb, lb) and system.x_ub == (ub, ub)
    assert system.u_lim == pytest.approx((u_lim,))
    assert system.state_dim == 2 and system.control_dim == 1
    assert system.has_component_form
    assert system.half_width == pytest.approx(ub)
    assert get_system(system.spec) is system


def test_bundled_names():
    assert set(BUNDLED) == {"vanderpol", "pendulum", "bicycle", "cartpole", "quadrotor", "unicycle"}
    for name in BUNDLED:
        assert get_system(name) is BUNDLED[name]
        assert get_system(BUNDLED[name]) is BUNDLED[name]


# ---------------------------------------------------------------------------------------------
# User systems


USER_SOURCE = """
    from coils import System

    def rhs(x, u, m, p):
        return [x[1], -p["k"] * m.sin(x[0]) + u[0]]

    MYSYS = System(name="mine", formula="x1' = x2; x2' = -k sin(x1) + u", x_lb=(-2, -1),
                   x_ub=(2, 1), u_lim=(3,), rhs=rhs, params={"k": 2.0})
    NOT_A_SYSTEM = 42
"""


def test_user_system_from_file(write_system_file):
    path = write_system_file(USER_SOURCE)
    system = get_system(f"{path}:MYSYS")
    assert isinstance(system, System)
    assert system.name == "mine"
    assert system.x_lb == (-2.0, -1.0) and system.x_ub == (2.0, 1.0) and system.u_lim == (3.0,)
    assert system.has_component_form
    assert system.spec["kind"] == "file" and system.spec["object"] == "MYSYS"
    x = torch.tensor([[0.4, -0.5], [1.0, 0.2]], dtype=torch.float64)
    u = torch.tensor([[1.5], [-2.0]], dtype=torch.float64)
    expected = torch.tensor([[-0.5, -2 * math.sin(0.4) + 1.5], [0.2, -2 * math.sin(1.0) - 2.0]],
                            dtype=torch.float64)
    torch.testing.assert_close(system.f(x, u), expected)
    # the stored spec finds the same system again
    again = get_system(dict(system.spec))
    assert again.name == "mine"
    torch.testing.assert_close(again.f(x, u), expected)


def test_relative_user_path_is_stored_absolute(write_system_file, tmp_path, monkeypatch):
    write_system_file(USER_SOURCE)
    monkeypatch.chdir(tmp_path)
    system = get_system("user_system.py:MYSYS")
    spec = dict(system.spec)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert get_system(spec).name == "mine"  # the stored spec does not depend on the cwd


def test_user_system_with_torch_f(write_system_file):
    path = write_system_file("""
        from coils import System
        SYS = System(name="tf", formula="xdot = -2 x + u", x_lb=(-1,), x_ub=(1,), u_lim=(1,),
                     torch_f=lambda x, u: -2 * x + u)
    """)
    system = get_system(f"{path}:SYS")
    assert not system.has_component_form
    out = system.f(torch.tensor([[0.5]]), torch.tensor([[0.25]]))
    torch.testing.assert_close(out, torch.tensor([[-0.75]]))


def _one_line_input_error(spec, *fragments):
    with pytest.raises(InputError) as info:
        get_system(spec)
    message = str(info.value)
    assert "\n" not in message and message
    for fragment in fragments:
        assert fragment in message
    return message


def test_unknown_name_raises():
    _one_line_input_error("vanderpool", "vanderpool")
    _one_line_input_error("")
    _one_line_input_error("model.txt:SYS")
    _one_line_input_error({"kind": "martian"})
    _one_line_input_error({"kind": "bundled", "name": "nope"}, "nope")


def test_missing_file_raises(tmp_path):
    _one_line_input_error(f"{tmp_path / 'nope.py'}:SYS", "nope.py")


def test_file_without_that_object_raises(write_system_file):
    path = write_system_file(USER_SOURCE)
    _one_line_input_error(f"{path}:OTHER", "OTHER")
    _one_line_input_error(f"{path}:NOT_A_SYSTEM", "NOT_A_SYSTEM")


def test_file_raising_on_import(write_system_file):
    path = write_system_file('raise RuntimeError("boom at import")\n', "bad.py")
    _one_line_input_error(f"{path}:SYS", "boom at import")
    path = write_system_file("def broken(:\n", "syntax.py")
    _one_line_input_error(f"{path}:SYS")


def test_invalid_system_definitions_raise():
    rhs = lambda x, u, m, p: [x[0]]
    assert not System(name="a", formula="", x_lb=(0,), x_ub=(1,), u_lim=(1,)).simulates  # data only: allowed
    with pytest.raises(InputError):
        System(name="b", formula="", x_lb=(0,), x_ub=(1,), u_lim=(1,), rhs=rhs,
               torch_f=lambda x, u: x)  # both forms
    with pytest.raises(InputError):
        System(name="c", formula="", x_lb=(1,), x_ub=(0,), u_lim=(1,), rhs=rhs)  # empty box
    with pytest.raises(InputError):
        System(name="d", formula="", x_lb=(0,), x_ub=(1,), u_lim=(0,), rhs=rhs)  # u_lim 0
    with pytest.raises(InputError):
        System(name="e", formula="", x_lb=(0,), x_ub=(1,), u_lim=(math.inf,), rhs=rhs)


# ---------------------------------------------------------------------------------------------
# The bundled systems with more states, against independent derivations


def test_cartpole_is_the_solution_of_its_equations_of_motion():
    """Barto, Sutton and Anderson's cart-pole (pole of half-length l, inertia 4/3 m_p l^2 about the
    pivot): (m_c + m_p) a + m_p l cos(theta) alpha - m_p l omega^2 sin(theta) = u and
    m_p l cos(theta) a + 4/3 m_p l^2 alpha - m_p g l sin(theta) = 0, solved for (a, alpha)."""
    system = get_system("cartpole")
    p = system.params
    rng = np.random.default_rng(0)
    x = rng.uniform(system.x_lb, system.x_ub, (50, 4))
    u = rng.uniform(-10, 10, (50, 1))
    xdot = system.f(torch.tensor(x), torch.tensor(u)).numpy()
    for (_, v, theta, omega), force, derivative in zip(x, u[:, 0], xdot):
        mass = np.array([[p["m_c"] + p["m_p"], p["m_p"] * p["l"] * np.cos(theta)],
                         [p["m_p"] * p["l"] * np.cos(theta), 4 / 3 * p["m_p"] * p["l"] ** 2]])
        rhs = [force + p["m_p"] * p["l"] * omega**2 * np.sin(theta), p["m_p"] * p["g"] * p["l"] * np.sin(theta)]
        a, alpha = np.linalg.solve(mass, rhs)
        assert derivative == pytest.approx([v, a, omega, alpha], rel=1e-9, abs=1e-12)
    assert system.state_dim == 4 and system.control_dim == 1 and system.has_component_form


def test_unicycle_is_the_tracking_error_of_a_robot_following_its_reference():
    """x_e, y_e: the reference's position in the robot's frame; theta_e = theta_r - theta. The
    robot moves with v = v_r + u_1, omega = omega_r + u_2; the error's derivative, by central
    differences of the two motions, is the system's f."""
    system = get_system("unicycle")
    v_r, omega_r = 1.0, 0.7
    system = dataclasses.replace(system, params={"v_r": v_r, "omega_r": omega_r})
    rng = np.random.default_rng(1)

    def error(robot, reference):
        (x, y, theta), (x_r, y_r, theta_r) = robot, reference
        c, s = np.cos(theta), np.sin(theta)
        return np.array([c * (x_r - x) + s * (y_r - y), -s * (x_r - x) + c * (y_r - y), theta_r - theta])

    def moved(pose, speed, turn, dt):
        x, y, theta = pose
        return np.array([x + dt * speed * np.cos(theta), y + dt * speed * np.sin(theta), theta + dt * turn])

    for _ in range(20):
        robot, reference = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        u = rng.uniform(-1, 1, 2)
        dt = 1e-6
        ahead = error(moved(robot, v_r + u[0], omega_r + u[1], dt), moved(reference, v_r, omega_r, dt))
        behind = error(moved(robot, v_r + u[0], omega_r + u[1], -dt), moved(reference, v_r, omega_r, -dt))
        xdot = system.f(torch.tensor(error(robot, reference))[None], torch.tensor(u)[None]).numpy()[0]
        assert xdot == pytest.approx((ahead - behind) / (2 * dt), abs=1e-6)
    assert system.state_dim == 3 and system.control_dim == 2


def test_quadrotor_is_newton_and_euler_for_two_rotors_about_hover():
    """Two rotors at +-l from the centre push along the body axis (-sin theta, cos theta) with
    thrusts T_i = m g / 2 + u_i: m a = (T_1 + T_2) (-sin theta, cos theta) - (0, m g) and
    I thetaddot = l (T_1 - T_2). Hover (x = 0, u = 0) is an equilibrium, and each thrust stays in
    [0, m g] over U."""
    system = get_system("quadrotor")
    p = system.params
    rng = np.random.default_rng(2)
    x = rng.uniform(system.x_lb, system.x_ub, (50, 6))
    u = rng.uniform(-np.asarray(system.u_lim), system.u_lim, (50, 2))
    xdot = system.f(torch.tensor(x), torch.tensor(u)).numpy()
    for state, inputs, derivative in zip(x, u, xdot):
        thrusts = p["m"] * p["g"] / 2 + inputs
        assert 0 <= thrusts.min() and thrusts.max() <= p["m"] * p["g"] + 1e-12
        theta = state[2]
        force = thrusts.sum() * np.array([-np.sin(theta), np.cos(theta)]) - np.array([0.0, p["m"] * p["g"]])
        expected = [*state[3:], *(force / p["m"]), p["l"] * (thrusts[0] - thrusts[1]) / p["I"]]
        assert derivative == pytest.approx(expected, rel=1e-9, abs=1e-12)
    hover = system.f(torch.zeros(1, 6, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64))
    assert torch.equal(hover, torch.zeros(1, 6, dtype=torch.float64))
    assert system.state_dim == 6 and system.control_dim == 2 and system.has_component_form
