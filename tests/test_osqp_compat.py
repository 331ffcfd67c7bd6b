"""The SQP's OSQP calls work with both OSQP lines: 0.6 (commonroad-clcs pins ~= 0.6.5) and 1.x.

Run under each installed release (the main environment has 1.x, the peers venv 0.6.x); the tests on
the real solver use whichever is installed, the spelling tests cover both.
"""

from __future__ import annotations

import warnings

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from formulations.sqp_osqp import OSQP_API, QpResult, SqpConfig, osqp_api, osqp_settings, osqp_solve

OLD, NEW = osqp_api("0.6.7.post3"), osqp_api("1.1.3")


def test_spelling_of_each_line():
    assert (OLD.polishing, OLD.warm_starting, OLD.solve_kwargs) == ("polish", "warm_start", ())
    assert (NEW.polishing, NEW.warm_starting) == ("polishing", "warm_starting")
    assert dict(NEW.solve_kwargs) == {"raise_error": False}
    assert osqp_api("0.6.3").polishing == "polish"
    assert osqp_api("2.0.0rc1").polishing == "polishing"


@pytest.mark.parametrize("bad", ["", "one.two", "0.5.2", None])
def test_unusable_versions_are_refused(bad):
    with pytest.raises(ValueError, match="version|too old"):
        osqp_api(bad)


def test_installed_release_is_detected():
    assert OSQP_API.version == tuple(int(p) for p in osqp.__version__.split(".")[:2])


@pytest.mark.parametrize("api", [OLD, NEW])
def test_settings_carry_the_config(api):
    cfg = SqpConfig(osqp_eps_abs=2e-4, osqp_eps_rel=3e-4, osqp_polishing=False, osqp_warm_starting=False,
                    osqp_max_iter=77)
    s = osqp_settings(cfg, api)
    assert s[api.polishing] is False and s[api.warm_starting] is False
    assert (s["eps_abs"], s["eps_rel"], s["max_iter"]) == (2e-4, 3e-4, 77)
    other = NEW if api is OLD else OLD
    assert other.polishing not in s and other.warm_starting not in s


def _box_qp():
    """min 1/2 |v|^2 + q.v  s.t.  0 <= v <= 1 with q = (1, -3): solution (0, 1), both bounds active."""
    return sp.csc_matrix(np.eye(2)), np.array([1.0, -3.0]), sp.csc_matrix(np.eye(2)), np.zeros(2), np.ones(2)


def _setup(settings):
    solver = osqp.OSQP()
    solver.setup(*_box_qp(), **settings)
    return solver


def test_installed_osqp_takes_the_settings_and_polishes():
    # loose ADMM tolerances: only polishing (reaching OSQP under its installed name) makes it exact
    settings = osqp_settings(SqpConfig(osqp_eps_abs=1e-2, osqp_eps_rel=1e-2, osqp_polishing=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # 1.x warns on 0.6 names and on solve() without raise_error
        res = osqp_solve(_setup(settings))
    assert res.info.status == "solved"
    assert res.info.status_polish == 1
    np.testing.assert_allclose(res.x, [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(res.y, [-1.0, 2.0], atol=1e-9)  # duals: grad f + y = 0 at the solution


def test_the_other_lines_spelling_is_not_accepted_silently():
    other = OLD if OSQP_API.polishing == "polishing" else NEW
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # 0.6 refuses 1.x names (TypeError); 1.x deprecates 0.6 names (DeprecationWarning)
        with pytest.raises((TypeError, ValueError, DeprecationWarning)):
            _setup(osqp_settings(SqpConfig(), other))


def test_infeasible_qp_gives_float_arrays_and_a_status():
    # x0 >= 2 and x0 <= 1: OSQP 0.6 returns None entries, 1.x a certificate; neither is a usable step
    a = sp.csc_matrix(np.array([[1.0, 0.0], [1.0, 0.0]]))
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.eye(2)), np.ones(2), a, np.array([2.0, -1e30]), np.array([1e30, 1.0]),
                 **osqp_settings(SqpConfig()))
    res = osqp_solve(solver)
    assert res.x.dtype == float and res.y.dtype == float and res.x.shape == (2,)
    qp = QpResult(res.x, res.y, str(res.info.status), int(res.info.iter), False)
    assert qp.infeasible and not qp.usable
