"""Robustness over random rigs (the real-rig issue's last target): rigs drawn within the
ranges a drive of this size spans, each identified (mode 0) and controlled, judged on
the plant's TRUE angles 10 s into control.  Prints the pass rate, the misses and the
worst figures; no asserts (a benchmark, not a test).

Ranges: k 0.11-0.25 N m/rad, B 4e-6-3e-5 N m s/rad, each load inertia +-15 % with the
controller told it within 2 %, k_t +-8 % and J_m +-15 % against the data sheet, Coulomb
friction up to 0.6 mN m, viscous up to 8e-6 N m s/rad, a static load torque within
+-1 mN m, encoder 2000, 4000 or 8000 counts, current noise 1-4 mA, current loop ideal,
800 or 3000 rad/s, any load controlled.  Targets: k_hat within 0.5 % (of the true k,
and of what the told inertias allow: :func:`sensorless.fits.told_stiffness`), final error within
0.05 deg (0.1 deg at 2000 counts: half a count is 0.09 deg), every load within 0.05 deg
peak-to-peak over the last second, no fault.

    python benchmarks/random_rigs.py [--draws 200] [--seed 1] [--workers 2]
        [--tau-coulomb N_m] [--encoder CPR] [--widened]

``--widened`` draws any drive (issue "Any drive"): besides the ranges above, the drive's
size S log-uniform over 1e-2 .. 1e3 (every torque-like quantity of the plant and of what
the controller is told times S), the stiffness factor log-uniform over 0.1 .. 25 (modes
0.3 .. 5x the rig's), n 1 .. 5 loads, the sample time log-uniform over 0.25 .. 2 ms (the
current loop's bandwidth 0, 0.8 or 3 / h), i_max such that the peak torque per inertia
is 0.3 .. 3x the rig's (log-uniform), encoders of 500 .. 2^20 counts/rev.  The final-error
target is 0.1 deg where a count is coarser than 0.05 deg at the load (below 7200
counts/rev), else 0.05 deg.

``--tau-coulomb`` sets every drawn rig's motor Coulomb friction (N m; beyond the range
above: 1e-3 is 5x the paper's rig), ``--encoder`` keeps only the rigs drawn with that
encoder; the draws themselves are those of the seed either way.
"""
from __future__ import annotations

import argparse
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # plain_loops

NOMINAL_J = (5.15299e-4, 5.15299e-4, 6.192707e-4)


def draw(rng: np.random.Generator) -> tuple[dict, dict]:
    """One rig: (plant parameters, controller parameters)."""
    J = tuple(float(j * rng.uniform(0.85, 1.15)) for j in NOMINAL_J)
    told = [float(j * rng.uniform(0.98, 1.02)) for j in J]
    cpr = int(rng.choice([2000, 4000, 8000]))
    plant = dict(k=float(rng.uniform(0.11, 0.25)), B=float(rng.uniform(4e-6, 3e-5)), J=J,
                 k_t=0.0406 * float(rng.uniform(0.92, 1.08)),
                 J_m=2.09e-5 * float(rng.uniform(0.85, 1.15)),
                 tau_coulomb=float(rng.uniform(0.0, 6e-4)), b_visc=float(rng.uniform(0.0, 8e-6)),
                 tau_load=(0.0, 0.0, float(rng.uniform(-1e-3, 1e-3))), encoder_cpr=cpr,
                 current_noise=float(rng.uniform(1e-3, 4e-3)),
                 current_bandwidth=float(rng.choice([0.0, 800.0, 3000.0])),
                 seed=int(rng.integers(1, 2**31)))
    ctrl = {"mode": 0, "controlled_mass": int(rng.integers(1, 4)), "encoder_cpr": cpr, "J": told}
    return plant, ctrl


#: the widened benchmark's encoders (counts/rev): incremental ones and 14-, 17- and
#: 20-bit absolute ones
WIDE_ENCODERS = (500, 1000, 2000, 4000, 8000, 2 ** 14, 2 ** 17, 2 ** 20)


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_widened(rng: np.random.Generator) -> tuple[dict, dict]:
    """One drive of any size, stiffness, n, sample time, current limit and encoder:
    (plant parameters, controller parameters)."""
    n = int(rng.integers(1, 6))
    S = _log_uniform(rng, 1e-2, 1e3)
    K = _log_uniform(rng, 0.1, 25.0)
    h = _log_uniform(rng, 2.5e-4, 2e-3)
    i_max = 2.0 * _log_uniform(rng, 0.3, 3.0)
    J = tuple(S * 5.15299e-4 * float(rng.uniform(0.85, 1.15)) for _ in range(n))
    told = [float(j * rng.uniform(0.98, 1.02)) for j in J]
    cpr = int(rng.choice(WIDE_ENCODERS))
    plant = dict(k=S * K * float(rng.uniform(0.11, 0.25)), B=S * math.sqrt(K) * float(rng.uniform(4e-6, 3e-5)),
                 J=J, k_t=S * 0.0406 * float(rng.uniform(0.92, 1.08)),
                 J_m=S * 2.09e-5 * float(rng.uniform(0.85, 1.15)),
                 tau_coulomb=S * float(rng.uniform(0.0, 6e-4)), b_visc=S * float(rng.uniform(0.0, 8e-6)),
                 tau_load=(0.0,) * (n - 1) + (S * float(rng.uniform(-1e-3, 1e-3)),), encoder_cpr=cpr,
                 current_noise=float(rng.uniform(1e-3, 4e-3)),
                 current_bandwidth=float(rng.choice([0.0, 0.8, 3.0])) / h,
                 seed=int(rng.integers(1, 2**31)))
    ctrl = {"mode": 0, "controlled_mass": int(rng.integers(1, n + 1)), "encoder_cpr": cpr,
            "J": told, "J_m_nom": S * 2.09e-5, "k_t_nom": S * 0.0406, "i_max": i_max,
            "sample_time": h}
    return plant, ctrl


def final_error_target(cpr: int) -> float:
    """The final-error target (deg): 0.1 where a count is coarser than 0.05 deg."""
    return 0.1 if 360.0 / cpr > 0.05 else 0.05


def is_still(fault: bool, err: float, p2p: float, cpr: int) -> bool:
    """The targets at rest: no fault, the final error (deg) within
    :func:`final_error_target`, every load within 0.05 deg p-p."""
    return not fault and abs(err) <= final_error_target(cpr) and p2p <= 0.05


def run_one(args: tuple[int, dict, dict]) -> dict:
    """Identify and control one rig; metrics on the true angles."""
    from plant_models.flexible_drive_model import DriveParameters
    from plain_loops import supervised_rest
    from sensorless.fits import told_stiffness

    i, plant, ctrl = args
    p2p, err, c = supervised_rest(plant, ctrl, t_max=600.0)
    cfg = c.cfg
    j = cfg.control.controlled_mass
    pl = DriveParameters(**plant)  # the plant's parameters, defaults filled in
    k_err = 100.0 * (c.out.k_hat / pl.k - 1.0) if c.out.k_hat else math.nan
    still = is_still(c.out.fault, err, p2p, plant["encoder_cpr"])
    ok = still and abs(k_err) <= 0.5
    # what k_hat can reach with the inertias the controller is told (fits.told_stiffness);
    # nothing to compare where no chain was identified
    k_told = (told_stiffness(np.array(c.chain.lines), pl.J_m, pl.J, pl.k, pl.B, pl.b_visc, cfg.drive)
              if c.chain is not None and c.out.k_hat else math.nan)
    k_err_told = 100.0 * (c.out.k_hat / k_told - 1.0) if math.isfinite(k_told) else math.nan
    dithered = bool(getattr(c.law, "dithering", False))  # the dither at rest ran
    return dict(i=i, ok=ok, still=still, err=err, p2p=p2p, k_err=k_err, fault=bool(c.out.fault),
                dithered=dithered,
                k_told_pct=100.0 * (k_told / pl.k - 1.0), k_err_told=k_err_told,
                ok_told=still and abs(k_err_told) <= 0.5,
                why=next((m for m in c.messages if "fault" in m), "")[:160], plant=plant, load=j,
                drive=(f"S {ctrl.get('k_t_nom', 0.0406) / 0.0406:.3g} h {1e3 * cfg.h:.3g} ms "
                       f"i_max {cfg.drive.i_max:.3g} A w1 {_first_mode(pl):.3g} rad/s"))


def _first_mode(pl) -> float:
    from flexdrive_common.chain import modal_frequencies
    return float(modal_frequencies(pl.J_m, pl.J, pl.k)[0])


#: Coulomb friction (N m) above which a rig counts as high-friction in the breakdown:
#: the misses gather there (the motor's stick-slip against the count noise's command).
HIGH_FRICTION = 4e-4


def print_classes(res: list[dict]) -> None:
    """Final-error and p-p pass rates by encoder resolution and by Coulomb friction
    (below / above :data:`HIGH_FRICTION`): where the misses are."""
    def rate(group: list[dict]) -> str:
        n = sum(r["still"] for r in group)
        return f"{n}/{len(group)} ({100.0 * n / len(group):.0f} %)" if group else "-"

    for cpr in sorted({r["plant"]["encoder_cpr"] for r in res}):
        g = [r for r in res if r["plant"]["encoder_cpr"] == cpr]
        lo = [r for r in g if r["plant"]["tau_coulomb"] <= HIGH_FRICTION]
        hi = [r for r in g if r["plant"]["tau_coulomb"] > HIGH_FRICTION]
        print(f"  {cpr} counts: {rate(g)} still; friction <= {1e3 * HIGH_FRICTION:g} mN m "
              f"{rate(lo)}, above {rate(hi)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tau-coulomb", type=float, default=None,
                    help="every rig's motor Coulomb friction (N m)")
    ap.add_argument("--encoder", type=int, default=None, help="only the rigs with this encoder")
    ap.add_argument("--widened", action="store_true",
                    help="drives of any size, stiffness, n, sample time, i_max and encoder")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    drawer = draw_widened if a.widened else draw
    jobs = [(i, *drawer(rng)) for i in range(a.draws)]
    if a.encoder is not None:
        jobs = [j for j in jobs if j[1]["encoder_cpr"] == a.encoder]
    if not jobs:
        ap.error(f"none of the {a.draws} rigs of seed {a.seed} has a {a.encoder}-count encoder")
    if a.tau_coulomb is not None:
        for _, plant, _ in jobs:
            plant["tau_coulomb"] = a.tau_coulomb
    with ProcessPoolExecutor(a.workers) as ex:
        res = list(ex.map(run_one, jobs))
    n_ok = sum(r["ok"] for r in res)
    print(f"{n_ok} of {len(res)} rigs meet every target ({100.0 * n_ok / len(res):.1f} %)")
    for r in res:
        if not (r["ok"] and r["ok_told"]):
            pl = r["plant"]
            print(f"  miss #{r['i']}: n {len(pl['J'])} load {r['load']} k {pl['k']:.3g} B {pl['B']:.1e} cpr "
                  f"{pl['encoder_cpr']} tau_c {1e3 * pl['tau_coulomb']:.3g} mN m tau_L "
                  f"{1e3 * pl['tau_load'][-1]:+.3g} mN m bw {pl['current_bandwidth']:.0f} {r['drive']}: k_err "
                  f"{r['k_err']:+.3f} % (against the told inertias' {r['k_err_told']:+.3f} %) err "
                  f"{r['err']:+.4f} deg p2p {r['p2p']:.4f} deg"
                  + (f" FAULT {r['why']}" if r["fault"] else ""))
    for key in ("err", "p2p", "k_err"):
        v = np.abs([r[key] for r in res if math.isfinite(r[key])])
        print(f"  |{key}|: median {np.median(v):.4f}, 95th percentile {np.percentile(v, 95):.4f}, "
              f"worst {v.max():.4f}")
    n_still = sum(r["still"] for r in res)
    print(f"{n_still} of {len(res)} rigs ({100.0 * n_still / len(res):.1f} %) meet the final-error "
          "and p-p targets without a fault (k_hat aside)")
    print_classes(res)
    dith = [r for r in res if r["dithered"]]
    print(f"the dither at rest ran in {len(dith)} rigs (from rest at 2000-4000 counts and from 16384 on, "
          f"elsewhere once the motor hunted); "
          f"{sum(r['still'] for r in dith)} of them end still, "
          f"{sum(r['still'] for r in res if not r['dithered'])} of the other {len(res) - len(dith)}")
    # k_hat's scale is the told inertias' (tests/test_identification.py: a plant scaled as
    # a whole is invisible from the motor side): k_hat against what they allow
    identified = [r for r in res if math.isfinite(r["k_err_told"])]
    told = np.array([r["k_told_pct"] for r in identified])
    net = np.abs([r["k_err_told"] for r in identified])
    print(f"the stiffness the told inertias allow (noise-free fit) is off the true k by "
          f"median {np.median(np.abs(told)):.3f} %, worst {np.max(np.abs(told)):.3f} %; k_hat "
          f"against it: median {np.median(net):.3f} %, 95th percentile "
          f"{np.percentile(net, 95):.3f} %, worst {net.max():.3f} %, within 0.5 % in "
          f"{100.0 * np.mean(net <= 0.5):.1f} % of the rigs")
    n_told = sum(r["ok_told"] for r in res)
    print(f"{n_told} of {len(res)} rigs ({100.0 * n_told / len(res):.1f} %) meet every target "
          "with k_hat judged against what the told inertias allow")


if __name__ == "__main__":
    main()
