"""Drives unlike the paper's rig, with the rig's sensors (8000 counts/rev, 2 mA of current
noise, Coulomb friction 0.2 mN m), mode 0 (identify, then control), the last load to 90
deg: each must reach the product's targets, judged on the plant's true angles 10 s into
control (tests/test_invariance.py checks the arithmetic of the scalings with ideal
sensors; here the count and the noise are in).

Independent truth: the plant's own stiffness (the controller is told the true inertias,
so ``sensorless.fits.told_stiffness`` is the plant's ``k``) and its true angles.

* Joints 16x stiffer: the chain's top mode at 0.36 / h, where the experiments' motor
  loop with the velocity filter at 0.3 / h lagged over 90 deg and oscillated at the
  current limit (identification faulted); its first mode 4x the rig's, so experiment 2
  runs again on a band of its own.
* A motor 8x lighter against the same loads: the rig's loop damping, carried by the
  drive's inertia, is 8x what the motor's own inertia takes at this sample time
  (``sensorless.excitation.MOTOR_LOOP_KD_MAX_H``); the loop oscillated, identification
  faulted and the hold after the fault ran away.
* Joints 16x stiffer at 4000 counts/rev: the dither runs from rest, at 3.5x the top
  mode (200 Hz), where 2 counts of the motor took 130 % of ``i_max``; the clipped dither
  drove the rigid mode into a cycle at the current limit ("not still").  The dither now
  takes at most 0.8 of ``i_max`` (``sensorless.dither.dither_plan``).
* Joints 8x stiffer with the current loop at 0.8 / h: its lag made experiment 2's motor
  loop oscillate at the current limit (20 % of the samples, k's interval 10.6 %); a run whose command sat
  at the limit and did not fit now runs again with the loop slower and no velocity
  filter (``sensorless.experiments.SATURATION_SHARE_MAX``).
* Joints 16x stiffer with the current loop at 0.8 / h: the top mode at 0.36 / h lies
  where the velocity path with the current loop lags 90 deg; experiment 1's loop
  oscillated (88 % of its commands at the limit) and identification faulted.  Experiment
  1 is now stopped and runs again slower and with no velocity filter.
* Joints 4x and 5x softer (the first mode 2x lower, the law's time 2x the rig's): the
  integrator held from the rig's 2 s after arriving, before the slower loop had settled
  it, and the load stayed 0.078 / 0.081 deg off.  ``integral_hold``'s default is now the
  rig's 2 s in the law's time.
* Joints 10x softer (the first mode 5.5 rad/s, its period 1.1 s against experiment 1's
  0.75 s plateau windows): experiment 1's rigid momentum balance read the swinging loads
  as k_t 33 % low and a 2.6 mN m Coulomb friction that is not there, and experiment 2's
  loop, in the drive's time, pinned the motor against the soft chain: k 38 % low and an
  interval of 13.6 %, a fault.  Experiment 1 now runs again in the chain's time once the
  band moves below the rig's, and experiment 2's loop is in its band's time: k within
  0.06 %.  At rest its loads still wander 0.02-0.06 deg (the friction's dead band at the
  loads, tau_c / k, is 10x the rig's), so it is not among the drives tested here.
"""
from __future__ import annotations

import json

import pytest

from flexdrive_common.chain import modal_frequencies
from plain_loops import supervised_rest
from plant_models.flexible_drive_model import DEFAULT_J, DriveParameters, FlexibleDriveModel
from sensorless import supervisor
from sensorless.config import ControllerConfig
from sensorless.experiments import F_INIT_RIG, band_for
from sensorless.supervisor import SensorlessController

#: the p-p target (deg); the final error's is the README's for the encoder (0.1 deg where
#: a count is coarser than 0.05 deg at the load, as benchmarks/random_rigs.py judges)
PP = 0.05
#: k_hat's error against the plant's stiffness (the told inertias are the true ones)
K_TOL = 0.005


def _drive(stiffness: float = 1.0, motor: float = 1.0, cpr: int = 8000,
           bw_h: float = 0.0) -> tuple[dict, dict]:
    """The rig with its joints ``stiffness`` x, its motor ``motor`` x, ``cpr`` counts/rev
    and a current loop of ``bw_h / h`` (0: ideal)."""
    J = tuple(DEFAULT_J)
    rig = dict(J_m=motor * 2.09e-5, J=J, k=stiffness * 0.1627, B=8.82e-6, k_t=0.0406,
               tau_coulomb=2e-4, b_visc=0.0, current_noise=2e-3, encoder_cpr=cpr, seed=1,
               current_bandwidth=bw_h / 1e-3)
    par = dict(J_m_nom=motor * 2.09e-5, k_t_nom=0.0406, J=list(J), i_max=2.0,
               encoder_cpr=cpr, controlled_mass=len(J))
    return rig, par


@pytest.mark.slow
@pytest.mark.parametrize("stiffness, motor, cpr, bw_h", [
    (16.0, 1.0, 8000, 0.0), (1.0, 0.125, 8000, 0.0), (16.0, 1.0, 4000, 0.0),
    (8.0, 1.0, 8000, 0.8), (16.0, 1.0, 8000, 0.8), (0.25, 1.0, 8000, 0.0),
    # at its targets' edge: over sensor-noise seeds 1-6, 3 of 6 end within them (this one,
    # 1, at 0.067 deg p-p and 0.061 deg off; docs/design.md, section 3.2)
    pytest.param(0.2, 1.0, 8000, 0.0, marks=pytest.mark.xfail(
        strict=True, reason="joints 5x softer: at the targets' edge, 3 of 6 noise seeds within"))],
    ids=["joints_16x_stiffer", "motor_8x_lighter", "joints_16x_stiffer_4000_counts",
         "joints_8x_stiffer_current_loop_0.8_per_h", "joints_16x_stiffer_current_loop_0.8_per_h",
         "joints_4x_softer", "joints_5x_softer"])
def test_the_drive_reaches_the_targets(stiffness: float, motor: float, cpr: int,
                                       bw_h: float) -> None:
    """Judged 10 s into control in the law's time: a chain whose first mode sits on a
    slower band than the rig's is controlled that much slower (the invariance in time,
    tests/test_invariance.py): 20 s for joints 4x and 5x softer."""
    rig, par = _drive(stiffness, motor, cpr, bw_h)
    w1 = float(modal_frequencies(rig["J_m"], rig["J"], rig["k"])[0])
    t_law = max(1.0, F_INIT_RIG / band_for(w1))
    pp, err, ctrl = supervised_rest(rig, par, seconds=10.0 * t_law, t_max=400.0)
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert abs(ctrl.out.k_hat / rig["k"] - 1.0) <= K_TOL, (ctrl.out.k_hat, rig["k"])
    assert abs(err) <= (0.1 if 360.0 / cpr > 0.05 else 0.05), err
    assert pp <= PP, pp


#: A single load on a tiny, fast drive (benchmarks/random_rigs.py --widened, seed 4049,
#: draw 9): torque 0.0145x the rig's, the mode at 452 rad/s = 0.115 / h (h 0.254 ms),
#: 4000 counts/rev, the controller told the inertias within 2-9 %.
TINY_FAST_ONE_LOAD = (
    dict(k=0.06509004937723743, B=7.908183746126816e-07, J=(7.143558687832111e-06,),
         k_t=0.0005816418934437208, J_m=3.32760304461322e-07, tau_coulomb=7.828463604264533e-06,
         b_visc=1.1195798397935972e-07, tau_load=(9.454100292740065e-06,), encoder_cpr=4000,
         current_noise=0.002975666449333816, current_bandwidth=0.0, seed=1896306104),
    dict(mode=0, controlled_mass=1, encoder_cpr=4000, J=[7.243532545973014e-06],
         J_m_nom=3.037592991419327e-07, k_t_nom=0.0005900778729742807, i_max=5.720209453596688,
         sample_time=0.00025433996407442713))


@pytest.mark.slow
def test_a_drive_whose_count_noise_took_half_the_limit_ends_still() -> None:
    """The count noise through the loop that damps a mode at 0.115 / h took about half of
    ``i_max`` with the observer's default disturbance random walks, and the default dither
    on top of it clipped in every period.  The count-noise rule
    (:func:`~sensorless.robustness.quiet_tuning`) quiets the command; the drive ends within
    the targets, judged as ``supervised_rest`` judges."""
    rig, par = TINY_FAST_ONE_LOAD
    pp, err, ctrl = supervised_rest(rig, par, seconds=10.0, t_max=300.0)
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert any("disturbance random walks" in n for n in ctrl.notes), ctrl.notes
    assert abs(err) <= 0.1, err  # a count is 0.09 deg
    assert pp <= PP, pp


@pytest.mark.slow
def test_a_dither_that_clips_at_the_limit_is_halved_and_restores(monkeypatch) -> None:
    """Without the count-noise rule (left out here, for a drive whose noise no quieter
    observer removes) the default dither (0.71 ``i_max``) on this drive clipped in every
    period, the feedback answered the clipped dither as motion of the chain and the motor
    swung 80 counts.  A dither that makes the command clip in two periods in a row is
    halved (``RestDither.watch``): the controller does not stop itself, and the state saved
    after the halving continues bit for bit."""
    monkeypatch.setattr(supervisor, "quiet_tuning", lambda dm, tuning, *a: (tuning, 0))
    rig, par = TINY_FAST_ONE_LOAD
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    plant = FlexibleDriveModel(DriveParameters(**rig))
    h = ctrl.cfg.h
    y, u, k, k_control, saved, th, us = plant.outputs, 0.0, 0, None, None, [], []
    while k_control is None or k < k_control + round(10.0 / h):
        o = ctrl.step(y.i_a, y.omega_m)
        if k_control is None and o.phase in (4, 9):
            k_control = k
        y, u, k = plant.step(u, 0.0, h), o.i_ref, k + 1
        th.append(y.theta)
        us.append(u)
        if saved is None and any("halved" in n for n in ctrl.notes):
            saved = (k, json.loads(json.dumps((ctrl.get_state(), plant.get_state(), u))))
        assert k * h < 300.0, ctrl.messages
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert saved is not None, ctrl.notes
    k0, (c_state, p_state, u) = saved
    ctrl = SensorlessController(ControllerConfig.from_parameters(par))
    ctrl.set_state(c_state)
    plant = FlexibleDriveModel(DriveParameters(**rig))
    plant.set_state(p_state)
    again = []
    for _ in range(round(0.5 / h)):
        y = plant.outputs
        u_next = ctrl.step(y.i_a, y.omega_m).i_ref
        plant.step(u, 0.0, h)
        u = u_next
        again.append(u)
    assert again == us[k0:k0 + len(again)]


#: Two drives of the widened benchmark behind current loops slower than the sample rate,
#: with fine encoders: a single load at 131072 counts/rev behind a ``0.8 / h`` loop (seed
#: 7777, draw 48: the innovation check stopped it, the count 20x off the observer's
#: prediction) and one behind a ``3 / h`` loop (seed 4049, draw 38: the command cycled at
#: the current limit).  The observer and the law's prediction held the current over each
#: step; they now follow its rise within the step (``DiscreteModel.gam_lag``).
BEHIND_A_SLOW_CURRENT_LOOP = {
    "fine_encoder_current_loop_0.8_per_h": (
        dict(k=0.02640436826328862, B=6.817758913709008e-07, J=(1.6460292975630133e-05,),
             k_t=0.0012055566502452814, J_m=5.981540991962768e-07, tau_coulomb=7.351791207011356e-06,
             b_visc=2.2299657218228102e-07, tau_load=(-2.421936637048477e-05,), encoder_cpr=131072,
             current_noise=0.0014225078689406275, current_bandwidth=1826.8986383883541, seed=332390284),
        dict(mode=0, controlled_mass=1, encoder_cpr=131072, J=[1.648977299002151e-05],
             J_m_nom=6.41498792792834e-07, k_t_nom=0.0012461651190138305, i_max=3.3166688720090525,
             sample_time=0.00043790059458675865)),
    "fine_encoder_current_loop_3_per_h": (
        dict(k=0.5338522407046112, B=3.0361004683202695e-05, J=(0.00025073387582639573,),
             k_t=0.018482857110887176, J_m=9.51829611135859e-06, tau_coulomb=7.567261986446785e-05,
             b_visc=1.958372066738425e-06, tau_load=(-3.286986974669817e-05,), encoder_cpr=131072,
             current_noise=0.0038115178651051073, current_bandwidth=8396.5439072992, seed=1458879966),
        dict(mode=0, controlled_mass=1, encoder_cpr=131072, J=[0.0002518446817395327],
             J_m_nom=9.483948066025636e-06, k_t_nom=0.018423363228738797, i_max=1.611526197926672,
             sample_time=0.0003572898603426667)),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BEHIND_A_SLOW_CURRENT_LOOP))
def test_a_drive_behind_a_slow_current_loop_reaches_the_targets(name: str) -> None:
    rig, par = BEHIND_A_SLOW_CURRENT_LOOP[name]
    pp, err, ctrl = supervised_rest(rig, par, seconds=10.0, t_max=300.0)
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert abs(err) <= 0.05, err
    assert pp <= PP, pp


#: A drive with a 20-bit encoder (widened benchmark, seed 9191, draw 85: two loads, a
#: 0.8 / h current loop, the controller told J_m 13 % light).  The innovation check's
#: 20 counts are 1.2e-4 rad here: the check stopped it 108 s in, though it controls it
#: within 0.0001 deg without the check.  Its bound now never falls below an ideal
#: encoder's (``MonitorConfig.sigma``).
TWENTY_BIT = (
    dict(k=20.0334738104738, B=0.0005057794150266732, J=(0.0032271026757038353, 0.0029161996292622378),
         k_t=0.2642077864817317, J_m=0.0001580234350162873, tau_coulomb=0.00012079569400198016,
         b_visc=1.0478872165985016e-05, tau_load=(0.0, -0.003924894110443012), encoder_cpr=1048576,
         current_noise=0.0015695471761310235, current_bandwidth=2378.152606111796, seed=1780861563),
    dict(mode=0, controlled_mass=1, encoder_cpr=1048576, J=[0.003190825711468827, 0.002924749412390025],
         J_m_nom=0.00013811138873341542, k_t_nom=0.26829293696539075, i_max=0.7263422789364613,
         sample_time=0.00033639556937768375))


@pytest.mark.slow
def test_a_twenty_bit_encoder_is_not_held_to_a_tighter_bound_than_an_ideal_one() -> None:
    pp, err, ctrl = supervised_rest(*TWENTY_BIT, seconds=10.0, t_max=300.0)
    assert ctrl.phase == 4 and not ctrl.out.fault, ctrl.messages
    assert abs(err) <= 0.05, err
    assert pp <= PP, pp
