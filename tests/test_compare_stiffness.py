"""``compare.stiffness --plan results.json``: a plan is driven on the scenario it was planned on."""

from __future__ import annotations

import argparse
import json

import pytest

from compare import records, stiffness
from compare.sim import retime
from dnfomp_nlp.astar import astar_trajectory
from dnfomp_nlp.scenarios import SCENARIOS, random_city


def _results(tmp_path, scenario, single: bool):
    """A compare.run-shaped results.json holding one run planned on ``scenario``."""
    traj = retime(astar_trajectory(scenario, n_poses=30), scenario.ego.desired_speed)
    run = {"scenario": scenario.name, "method": "ipopt", "seed": 3, "collision_free": True,
           "trajectory": traj.to_dict()}
    other = SCENARIOS["crossing"]().to_dict()
    doc = records.results_document({"crossing": other, scenario.name: scenario.to_dict()}, [run])
    if single:
        doc = records.results_document({scenario.name: scenario.to_dict()}, [run])
    path = tmp_path / "results.json"
    path.write_text(json.dumps(records.jsonable(doc)))
    return path


def _args(plan, scenario=None):
    return argparse.Namespace(plan=plan, scenario=scenario, method=None, seed=None)


@pytest.mark.parametrize("single", [False, True])
def test_a_random_run_is_driven_on_its_own_map(tmp_path, single):
    city = random_city(3)
    scenario, traj, label = stiffness.resolve_plan(_args(_results(tmp_path, city, single)))
    assert scenario.name == city.name and scenario.to_dict() == city.to_dict()
    assert "ipopt seed 3" in label and traj.n > 30


def test_a_plan_is_not_driven_on_another_scenario(tmp_path, capsys):
    plan = _results(tmp_path, random_city(3), single=False)
    with pytest.raises(stiffness.UsageError, match="only driven on its own scenario"):
        stiffness.resolve_plan(_args(plan, "crossing"))
    assert stiffness.main(["--plan", str(plan), "--scenario", "crossing", "--out", str(tmp_path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_an_unwritable_out_is_reported_before_driving(tmp_path, capsys):
    plan = _results(tmp_path, random_city(3), single=True)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert stiffness.main(["--plan", str(plan), "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr()
    assert "not writable" in err.err and "Driving" not in err.out
