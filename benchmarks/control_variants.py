"""Control-phase variants on the random rigs, each rig identified once: how a choice of
the controller's parameters at rest (``dither``, ``dither_trigger``, ``integral_hold``,
...) does on the drives of ``random_rigs.py``, without identifying every rig again.

Each draw is identified (mode 0) once and its controller and plant are saved, through
their own state (``get_state``, what the FMU saves), one step before control starts, as
a JSON file in ``--cache``.  Every run then restores that state with the controller's
parameters changed by ``--set NAME=VALUE`` (the FMU's parameter names) and controls 10 s,
judged as ``random_rigs.py`` judges (final error, every load's p-p over the last second,
no fault; k_hat is the identification's and does not change).  Prints the rigs that
meet the targets without the change and with it, and each rig that changes side.

    python benchmarks/control_variants.py [--widened] [--seed 4049] [--draws 100]
        [--cache DIR] [--set dither_trigger=1.5 ...] [--workers 2]

The cache holds the controller's own state, so it belongs to the version that saved it
(delete it after a change to the controller).  A parameter the identification reads is refused (the saved identification would not be
what it made).  The identification takes about as long as ``random_rigs.py``; a variant
run about a tenth of it.
"""
from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import random_rigs
from plain_loops import rest_figures  # random_rigs put tests/ on the path

#: parameters that only the control phase reads (the saved identification stands)
CONTROL_PARAMETERS = ("dither", "dither_freq", "dither_trigger", "integral_hold", "kp", "ki",
                      "kd", "trajectory_time", "fault_reaction", "fault_hold_time")
SECONDS = 10.0


def _make(rig: dict, par: dict):
    from plant_models.flexible_drive_model import DriveParameters, FlexibleDriveModel
    from sensorless.config import ControllerConfig
    from sensorless.supervisor import SensorlessController
    return (SensorlessController(ControllerConfig.from_parameters(par)),
            FlexibleDriveModel(DriveParameters(**rig)))


def snapshot(job: tuple[int, dict, dict, str]) -> tuple[int, str]:
    """Identify draw ``i`` and save its state one step before control starts (two passes:
    the first finds the step, the second stops there); ``'fault'`` / ``'none'`` if the
    identification faulted or never ended within 600 s (kept in the cache as well)."""
    i, rig, par, path = job
    if Path(path).exists():
        return i, json.loads(Path(path).read_text()).get("status", "saved")
    k_control = None
    for stop in (None, "here"):
        ctrl, plant = _make(rig, par)
        h, u, k = ctrl.cfg.h, 0.0, 0
        y = plant.outputs
        while stop is None or k < k_control:
            o = ctrl.step(y.i_a, y.omega_m)
            if stop is None and o.phase in (4, 9):
                if o.phase == 9:
                    Path(path).write_text(json.dumps({"status": "fault"}))
                    return i, "fault"
                k_control = k
                break
            y, u, k = plant.step(u, 0.0, h), o.i_ref, k + 1
            if k * h > 600.0:
                Path(path).write_text(json.dumps({"status": "none"}))
                return i, "none"
    Path(path).write_text(json.dumps({"rig": rig, "par": par, "k": k, "u": u,
                                      "ctrl": ctrl.get_state(), "plant": plant.get_state()}))
    return i, "saved"


def control(job: tuple[int, str, dict]) -> dict | None:
    """Restore draw ``i``'s state with the parameters ``changes`` and control 10 s."""
    i, path, changes = job
    if not Path(path).exists():
        return None
    d = json.loads(Path(path).read_text())
    if "status" in d:  # identification faulted or never ended
        return None
    ctrl, plant = _make(d["rig"], {**d["par"], **changes})
    try:
        ctrl.set_state(d["ctrl"])
        plant.set_state(d["plant"])
    except KeyError as e:
        raise SystemExit(f"{path}: saved by another version of the controller (no {e}): "
                         "delete the cache and identify again") from None
    y, u, k, h = plant.outputs, d["u"], d["k"], ctrl.cfg.h
    t_end, th = (k + round(SECONDS / h)) * h, []
    while k * h < t_end:
        o = ctrl.step(y.i_a, y.omega_m)
        y, u, k = plant.step(u, 0.0, h), o.i_ref, k + 1
        th.append(y.theta)
    p2p, err = rest_figures(th, ctrl)
    cpr = d["rig"]["encoder_cpr"]
    return dict(i=i, cpr=cpr, err=err, p2p=p2p, fault=bool(o.fault),
                still=random_rigs.is_still(o.fault, err, p2p, cpr))


def _value(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    if name not in CONTROL_PARAMETERS:
        raise argparse.ArgumentTypeError(f"{name!r}: only parameters the control phase reads "
                                         f"can vary here: {', '.join(CONTROL_PARAMETERS)}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name} = {value!r} is not a number") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--seed", type=int, default=4049)
    ap.add_argument("--widened", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("runs/control_variants"))
    ap.add_argument("--set", type=_value, action="append", default=[], dest="changes",
                    metavar="NAME=VALUE")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    drawer = random_rigs.draw_widened if a.widened else random_rigs.draw
    kind = "widened" if a.widened else "standard"
    a.cache.mkdir(parents=True, exist_ok=True)
    paths = [str(a.cache / f"{kind}_{a.seed}_{i}.json") for i in range(a.draws)]
    jobs = [(i, *drawer(rng), paths[i]) for i in range(a.draws)]
    changes = dict(a.changes)
    with ProcessPoolExecutor(a.workers) as ex:
        made = list(ex.map(snapshot, jobs))
        base = list(ex.map(control, [(i, p, {}) for i, p in enumerate(paths)]))
        var = list(ex.map(control, [(i, p, changes) for i, p in enumerate(paths)])) if changes else base
    n_id = sum(1 for _, s in made if s == "saved")
    print(f"{kind} seed {a.seed}: {n_id} of {a.draws} draws reach control "
          f"({sum(1 for _, s in made if s == 'fault')} faulted in identification)")
    print(f"  without a change: {sum(r['still'] for r in base if r)} end still")
    if changes:
        print(f"  with {', '.join(f'{k} = {v:g}' for k, v in changes.items())}: "
              f"{sum(r['still'] for r in var if r)} end still")
        for b, v in zip(base, var):
            if b and v and b["still"] != v["still"]:
                print(f"    #{b['i']} ({b['cpr']} counts): {'passes' if v['still'] else 'misses'} "
                      f"with the change: p2p {b['p2p']:.4f} -> {v['p2p']:.4f} deg, err "
                      f"{b['err']:+.4f} -> {v['err']:+.4f} deg" + (" FAULT" if v["fault"] else ""))


if __name__ == "__main__":
    main()
