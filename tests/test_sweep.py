"""``flexdrive sweep``: robustness maps on Dask (harness.sweep_space, harness.sweep,
harness.sweep_table, harness.workflows.sweep).

One short mode-2 set-point scenario (6 s simulated) over a grid of the controller's
``g_dist`` (100 and 1500: the controller FMU refuses 1500 at initialisation, which the
scenario checks let through, so two points fail to run) and two samples of the plant's
``k``: four points. The local cluster runs them in two goes (``--limit 2``, then the
rest: the restart skips the two it has); a separately started ``dask scheduler`` with
one ``dask worker`` on loopback runs them too (three, then the fourth); both tables must hold the same values and
metrics, and one point's metrics must equal a direct run of it in this process.
"""
from __future__ import annotations

import csv
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from harness.cli import main
from harness.naming import CONTROLLER_FMU, PLANT_FMU, ROOT

pytestmark = pytest.mark.skipif(not (PLANT_FMU.is_file() and CONTROLLER_FMU.is_file()),
                                reason="dist/ has no FMUs (run `flexdrive build`)")

SCENARIO = """\
name = "sweep_short"
description = "mode 2: a 90 deg set-point on load 3, short, for the sweep tests"
kind = "setpoint"
duration = 6.0
seed = 3
record_every = 10
record = ["plant.theta[1]", "plant.theta[2]", "plant.theta[3]", "controller.theta_hat[3]",
          "controller.theta_ref_traj", "controller.phase", "controller.k_hat"]

[plant]
encoder_cpr = 8000
current_noise = 2e-3
tau_coulomb = 2e-4

[controller]
mode = 2
controlled_mass = 3
theta_ref = 1.5707963267948966

[targets.final_error]
metric = "final_error_deg"
max = 0.05
[targets.still]
metric = "residual_p2p_deg"
max = 0.05
"""
VARY = ["--vary", "controller.g_dist=100,1500", "--vary", "plant.k=0.14:0.18",
        "--samples", "2", "--seed", "5", "--no-plots"]
#: Columns that depend on where and when a point ran, not on what it computed.
WHERE = {"worker", "wall_s", "peak_rss_mb"}


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("scn") / "sweep_short.toml"
    path.write_text(SCENARIO, encoding="utf-8")
    return path


def _table(out: Path) -> dict[str, dict[str, str]]:
    with (out / "results.csv").open(encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    by_index = {r["index"]: r for r in rows}
    assert len(by_index) == len(rows), "a point was written twice"
    return by_index


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("vary, says", [
    ("plant.kk=0.1:0.2", "no such variable"),
    ("plant.k=0.2:0.1", "LO 0.2 > HI 0.1"),
    ("plant.k=-0.1:0.2", "-0.1 is out of range"),
    ("controller.controlled_mass=1,4", "4 is out of range"),
    ("velocity=1:2", "unknown name 'velocity'"),
])
def test_a_bad_vary_is_refused_before_anything_runs(scenario: Path, tmp_path: Path, capsys,
                                                    vary: str, says: str) -> None:
    out = tmp_path / "out"
    assert main(["sweep", str(scenario), "--vary", "plant.current_noise=0:1e-3",
                 "--vary", vary, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1
    assert not out.exists()


def test_points_are_seeded_halton_samples_times_the_grid(scenario: Path) -> None:
    from scipy.stats import qmc

    from harness.scenarios import load_scenario
    from harness.sweep_space import parse_vary, sample_points

    scn = load_scenario(scenario)
    varies = parse_vary(["controller.g_dist=50,100", "plant.k=0.14:0.18",
                         "plant.encoder_cpr=1000:1003"])
    pts = sample_points(scn, varies, 8, seed=5)
    assert pts == sample_points(scn, varies, 8, seed=5)
    assert pts != sample_points(scn, varies, 8, seed=6)
    assert [p["controller.g_dist"] for p in pts] == [50] * 8 + [100] * 8
    u = qmc.Halton(d=2, scramble=True, seed=5).random(8)
    for half in (pts[:8], pts[8:]):
        assert [p["plant.k"] for p in half] == [0.14 + x * (0.18 - 0.14) for x in u[:, 0]]
        cpr = [p["plant.encoder_cpr"] for p in half]
        assert cpr == [1000 + int(x * 4) for x in u[:, 1]]
        assert all(isinstance(c, int) and 1000 <= c <= 1003 for c in cpr)
    more = sample_points(scn, varies, 16, seed=5)  # more samples extend the sequence
    assert more[:8] == pts[:8] and more[16:24] == pts[8:]


def test_a_worker_opens_the_fmus_once() -> None:
    from harness.sweep import FmuFile, close_worker_cosimulations, worker_cosimulation

    plant, controller = FmuFile.read(PLANT_FMU), FmuFile.read(CONTROLLER_FMU)
    try:
        first, opened = worker_cosimulation(plant, controller)
        again, reopened = worker_cosimulation(plant, controller)
        assert opened and not reopened and again is first
    finally:
        assert close_worker_cosimulations() == 1


def test_local_resumed_and_separate_scheduler_give_the_same_table(
        scenario: Path, tmp_path: Path, capsys) -> None:
    from harness.report import evaluate
    from harness.runner import run_scenario
    from harness.scenarios import load_scenario

    local = tmp_path / "local"
    args = ["sweep", str(scenario), *VARY, "--out", str(local), "--workers", "2"]
    assert main([*args, "--limit", "2"]) == 1  # not every point has run
    assert len(_table(local)) == 2
    assert "ran 2 points (0 were in the table already)" in capsys.readouterr().out
    assert main(args) == 1                       # targets missed / runs failed
    assert "ran 2 points (2 were in the table already)" in capsys.readouterr().out
    table = _table(local)
    assert sorted(table) == ["0", "1", "2", "3"]
    failed = {i for i, r in table.items() if r["status"] == "failed"}
    assert {table[i]["controller.g_dist"] for i in failed} == {"1500"}
    assert all("g_dist" in table[i]["error"] for i in failed)
    ran = [i for i in table if i not in failed]
    assert len(ran) == 2 and all(table[i]["final_error_deg"] for i in ran)
    assert {table[i]["plant.k"] for i in ran} == {table[i]["plant.k"] for i in failed}

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    common = dict(cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], **common)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address,
                                       "--nthreads", "1", "--nworkers", "1", "--host",
                                       "127.0.0.1", "--no-dashboard"], **common))
        from distributed import Client

        deadline = time.monotonic() + 60
        while True:  # the scheduler takes a moment to listen
            try:
                with Client(address, timeout=5) as client:
                    client.wait_for_workers(1, timeout=60)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        remote = tmp_path / "remote"
        for limit in (["--limit", "3"], []):  # two sweeps on one cluster (the FMUs sent twice)
            assert main(["sweep", str(scenario), *VARY, "--out", str(remote),
                         "--scheduler", address, *limit]) == 1
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs[::-1]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    other = _table(remote)
    assert sorted(other) == sorted(table)
    for i in table:
        mine = {k: v for k, v in table[i].items() if k not in WHERE}
        theirs = {k: v for k, v in other[i].items() if k not in WHERE}
        assert mine == theirs, f"point {i}"
    assert len({other[i]["worker"] for i in other}) == 1  # one worker ran them all

    # Complete: nothing runs again; the summary counts the table, the map is drawn.
    assert VARY[-1] == "--no-plots"
    assert main(["sweep", str(scenario), *VARY[:-1], "--out", str(local),
                 "--axes", "plant.k,controller.g_dist"]) == 1
    assert "ran 0 points (4 were in the table already)" in capsys.readouterr().out
    passed = sum(1 for r in table.values() if r["passed"] == "1")
    summary = (local / "summary.txt").read_text(encoding="utf-8")
    assert f"pass rate (every target met): {passed}/4" in summary
    assert "2 ran to the end, 2 failed to run" in summary
    assert (local / "sweep.png").read_bytes()[:4] == b"\x89PNG"

    # One point's metrics are those of a direct run of the scenario at that point.
    row = table[ran[0]]
    point = {"controller.g_dist": int(row["controller.g_dist"]), "plant.k": float(row["plant.k"])}
    scn = load_scenario(scenario).with_overrides(point)
    rep = evaluate(scn, [({}, run_scenario(scn, None, progress=False).traces)])
    for r in rep.rows:
        assert float(row[r.metric]) == r.value, r.metric
