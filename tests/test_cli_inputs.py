"""Every bad input of ``python -m compare.run`` is one stderr line and exit status 2, before any work.

"Before any work": nothing was planned, so the output folder holds no journal and no results.
"""

from __future__ import annotations

import copy
import json

import pytest

from compare import records
from compare.run import main
from compare.sweep import connect
from dnfomp_nlp.scenarios import SCENARIOS

BASE = ["--methods", "ipopt,adam", "--seeds", "1"]


def _scenario_file(tmp_path, name: str, change) -> str:
    data = copy.deepcopy(SCENARIOS["crossing"]().to_dict())
    data["name"] = name
    change(data)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(data))
    return str(path)


def _walled(data: dict) -> None:
    """A wall from edge to edge between start and goal: no route."""
    xmin, ymin, xmax, ymax = data["bounds"]
    x = 0.5 * (data["start"]["x"] + data["goal"]["x"])
    data["static_obstacles"] = [*data["static_obstacles"],
                                [[x - 2.0, ymin], [x + 2.0, ymin], [x + 2.0, ymax], [x - 2.0, ymax]]]
    data["moving_obstacles"] = []


def _bad(argv, capsys, out, needle: str) -> None:
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert needle in err[0] and "Traceback" not in err[0], err[0]
    assert not (out / records.JOURNAL).exists() and not (out / "results.json").exists()  # nothing ran


@pytest.mark.parametrize("argv, needle", [
    # sizes with plausible bounds
    (["--n-poses", "2"], "--n-poses"),
    (["--n-poses", "5000"], "--n-poses must be between 3 and 1000"),
    (["--jobs", "0"], "--jobs"),
    (["--jobs", "2", "--dask", "tcp://127.0.0.1:1"], "exclude each other"),
    (["--threads", "0"], "--threads"),
    # --set syntax
    (["--set", "ipopt"], "METHOD.PATH=VALUE"),
    (["--set", "ipopt.=3"], "METHOD.PATH=VALUE"),
    (["--set", "sqp_osqp.max_iter=3"], "not among --methods"),
    (["--set", "ipopt.max_iter=3", "--set", "ipopt.max_iter=4"], "given twice"),
    # --set values: typed, range-checked, named (make_config's checks)
    (["--set", "ipopt.max_iter=notanumber"], "max_iter"),
    (["--set", "ipopt.max_iter=1.5"], "max_iter"),
    (["--set", "ipopt.solver.max_iter=true"], "max_iter"),
    (["--set", "ipopt.weights=1"], "weights"),
    (["--set", "ipopt.tol=nan"], "tol"),
    (["--set", "ipopt.no_such_option=1"], "no_such_option"),
    (["--set", "ipopt.field.activation=banana"], "activation"),
    (["--set", "ipopt.activation=relu"], "ambiguous"),  # a leaf name two subtrees share
    (["--set", "ipopt.velocity=fast"], "velocity"),
])
def test_bad_options_and_sizes(argv, needle, capsys, tmp_path):
    _bad(["--scenario", "crossing", *BASE, *argv], capsys, tmp_path / "out", needle)


def test_an_unwritable_out_is_found_before_any_work(capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["--scenario", "crossing", *BASE, "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not writable" in err[0]


def test_a_walled_off_goal_is_found_before_any_run(capsys, tmp_path):
    path = _scenario_file(tmp_path, "walled", _walled)
    _bad(["--scenario", path, *BASE], capsys, tmp_path / "out", "no initial path")


@pytest.mark.parametrize("change, needle", [
    (lambda d: d["ego"].__setitem__("width", True), "width"),  # no bool for a number
    (lambda d: d["start"].__setitem__("x", "20"), "start.x"),  # no numeric strings
    (lambda d: d.__setitem__("bounds", [0.0, 0.0, 1e6, 1e6]), "bounds"),  # A* would ask for TiBs
])
def test_bad_scenario_json(change, needle, capsys, tmp_path):
    _bad(["--scenario", _scenario_file(tmp_path, "bad", change), *BASE], capsys, tmp_path / "out", needle)


def test_an_implausible_speed_is_bad_input(tmp_path):
    from dnfomp_nlp.scenario import load_scenario

    path = _scenario_file(tmp_path, "fast", lambda d: d["ego"].__setitem__("desired_speed", 1e6))
    with pytest.raises(ValueError, match="desired_speed"):  # what compare.run reports as exit 2
        load_scenario(path)


@pytest.mark.parametrize("text", ["<foo><bar/></foo>", "<foo><bar>", "not xml at all"])
def test_a_file_that_is_not_commonroad_xml(text, capsys, tmp_path):
    path = tmp_path / "map.xml"
    path.write_text(text)
    _bad(["--scenario", str(path), *BASE], capsys, tmp_path / "out", "map.xml")


def test_a_scenario_folder_without_scenarios_or_with_a_bad_one(capsys, tmp_path):
    folder = tmp_path / "maps"
    folder.mkdir()
    (folder / "notes.txt").write_text("no scenario here")
    _bad(["--scenario", str(folder), *BASE], capsys, tmp_path / "out", "no .json or .xml")
    _scenario_file(folder, "good", lambda d: None)
    _scenario_file(folder, "walled", _walled)
    _bad(["--scenario", str(folder), *BASE], capsys, tmp_path / "out", "walled")


def test_a_bad_thread_setting_in_the_environment(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("DNFOMP_TORCH_THREADS", "many")
    _bad(["--scenario", "crossing", *BASE], capsys, tmp_path / "out", "DNFOMP_TORCH_THREADS")


def test_an_unreachable_dask_scheduler_is_bad_input():
    pytest.importorskip("distributed")
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        connect("tcp://127.0.0.1:9", timeout_s=1.0)
