"""Latency of the control step (EKF update + RTI NMPC), and the same OCP in do-mpc.

A 60 s closed loop at 50 Hz: the plant is the MPC model itself (RK4) under a
constant external force, measured with seeded noise; the EKF estimates the
force and the NMPC tracks a plan from the planner (5 deg slope, three
waypoints; held at its end). Timed per step: ``ekf.step`` (predict, then
update) ``+ nmpc.step``.

Beside it, the same optimal control problem -- the same RK4 shooting model,
Eq. 22 weights with the same terminal weight, the same input bounds, soft
state bounds -- is set up the way a user of do-mpc would (do-mpc from PyPI,
IPOPT solving it to convergence at every step, do-mpc's own warm start) and
flown in the same loop with the same EKF. Printed: p50 / p99 / max per step,
tracking RMS of both, and the ratio of the medians.

Usage::

    python benchmarks/bench_mpc.py [--duration 60] [--dompc-duration 60] [--no-dompc] [--repeat 3]
                                   [--dompc-repeat 3]

Writes ``bench-results/mpc.json``. do-mpc is the optional ``bench`` extra
(``pip install -e '.[bench]'``); without it that part is skipped.
Timings on a shared 2-core machine are noisy.

The public ``Tracker`` (EKF + NMPC behind ``update``) flies the same loop; its
``update`` time is the figure of issue 13's target (>= 120x faster than do-mpc,
p99 <= 1.5 p50).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

from terrainflight import vehicles as V
from terrainflight.config import ControllerConfig, mission_from_dict
from terrainflight.control.ekf import DisturbanceEKF
from terrainflight.control.nmpc import NMPC
from terrainflight.control.tracker import Measurement, Tracker
from terrainflight.planning.mission import plan_mission

P = V.FRIENDS_HEXACOPTER
DT = 0.02
F_TRUE = np.array([1.5, -2.5, 0.0])  # constant external force on the plant [N]
NOISE = np.r_[[0.005] * 3, [0.01] * 3, [0.002] * 3]  # measurement noise std (p, v, eta)
OUT = Path(__file__).resolve().parents[1] / "bench-results" / "mpc.json"


def make_plan():
    """The reference: a planner Plan over a gentle slope."""
    mission = mission_from_dict(
        {
            "terrain": {
                "synthetic": {"kind": "slope", "size_m": [120, 120], "resolution_m": 2.0, "slope_deg": 5}
            },
            "waypoints": {"crs": "local", "points": [[-20, -10], [0, 8], [20, 0]]},
            "planner": {"nodes_per_segment": 40},
        }
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = plan_mission(mission)
    if not plan.ok:
        raise SystemExit(f"planner failed ({plan.status}); cannot benchmark")
    return plan


def closed_loop(
    control: Callable[[float, DisturbanceEKF], tuple[np.ndarray, float]],
    plan,
    duration: float,
    seed: int = 0,
    jit: bool = True,
) -> dict[str, float]:
    """Fly ``duration`` [s]; ``control(t, ekf) -> (mpc_input, yaw_cmd)`` is timed with the EKF.

    ``jit``: the EKF's fused step compiled (as the NMPC's stage linearization with ``jit``).
    """
    plant = V.rk4_step(V.mpc_model(P), DT, 2)
    ekf = DisturbanceEKF(P, ControllerConfig().ekf, jit=jit)
    rng = np.random.default_rng(seed)
    xr0, _ = plan.sample(0.0)
    x = np.r_[xr0[V.PLANNER_STATE.sl("p")], xr0[V.PLANNER_STATE.sl("v")], xr0[V.PLANNER_STATE.sl("eta")]]
    ekf.reset(measurement=x)
    u_prev = None
    times, cpu, errors, f_err = [], [], [], []
    for i in range(round(duration / DT)):
        t = i * DT
        z = x + rng.normal(0.0, NOISE)
        tic, tic_cpu = time.perf_counter(), time.process_time()
        if u_prev is not None:
            ekf.step(u_prev, DT, z)  # predict over DT with the last command, then update with z
        else:
            ekf.update(z)
        u, yaw_cmd = control(t, ekf)
        times.append(time.perf_counter() - tic)
        cpu.append(time.process_time() - tic_cpu)
        u_prev = np.r_[u, yaw_cmd]
        x = np.asarray(plant(x, u, np.r_[F_TRUE, yaw_cmd]), dtype=float).ravel()
        xr, _ = plan.sample(t + DT)
        errors.append(float(np.linalg.norm(x[:3] - xr[V.PLANNER_STATE.sl("p")])))
        f_err.append(float(np.linalg.norm(ekf.f_ext - F_TRUE)))
    ms = 1e3 * np.asarray(times)
    cpu_ms = 1e3 * np.asarray(cpu)
    e = np.asarray(errors)
    return {
        "steps": len(times),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        # CPU time of the process (all its threads): what the step costs without preemption by other load
        "cpu_p50_ms": float(np.percentile(cpu_ms, 50)),
        "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "cpu_max_ms": float(cpu_ms.max()),
        "tracking_rms_m": float(np.sqrt(np.mean(e**2))),
        "tracking_max_m": float(e.max()),
        "force_rms_error_n": float(np.sqrt(np.mean(np.square(f_err[len(f_err) // 10 :])))),
    }


def tracker_loop(
    config: ControllerConfig, plan, duration: float, seed: int = 0
) -> tuple[dict[str, float], Tracker]:
    """The same loop flown by the public ``Tracker``: ``Tracker.update(t, Measurement)`` is timed.

    Same plant, force, noise and reference as :func:`closed_loop`; the tracker runs its own
    EKF (predict with its last setpoint, update with the measurement) and its NMPC.
    """
    tracker = Tracker(P, config).track(plan)
    plant = V.rk4_step(V.mpc_model(P), DT, 2)
    rng = np.random.default_rng(seed)
    xr0, _ = plan.sample(0.0)
    x = np.r_[xr0[V.PLANNER_STATE.sl("p")], xr0[V.PLANNER_STATE.sl("v")], xr0[V.PLANNER_STATE.sl("eta")]]
    times, cpu, errors = [], [], []
    for i in range(round(duration / DT)):
        t = i * DT
        z = x + rng.normal(0.0, NOISE)
        m = Measurement(z[0:3], z[3:6], z[6:9])
        tic, tic_cpu = time.perf_counter(), time.process_time()
        sp = tracker.update(t, m)
        times.append(time.perf_counter() - tic)
        cpu.append(time.process_time() - tic_cpu)
        x = np.asarray(
            plant(x, [sp.thrust_mps2, sp.roll, sp.pitch], np.r_[F_TRUE, sp.yaw]), dtype=float
        ).ravel()
        xr, _ = plan.sample(t + DT)
        errors.append(float(np.linalg.norm(x[:3] - xr[V.PLANNER_STATE.sl("p")])))
    ms, cpu_ms, e = 1e3 * np.asarray(times), 1e3 * np.asarray(cpu), np.asarray(errors)
    return {
        "steps": len(times),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "cpu_p50_ms": float(np.percentile(cpu_ms, 50)),
        "cpu_p99_ms": float(np.percentile(cpu_ms, 99)),
        "tracking_rms_m": float(np.sqrt(np.mean(e**2))),
        "force_rms_error_n": float(np.linalg.norm(tracker.force_estimate - F_TRUE)),
    }, tracker


def rti_controller(config: ControllerConfig, plan) -> tuple[Callable, NMPC, dict[str, list]]:
    """The NMPC as a closed-loop controller, and the lists its per-step figures go to.

    ``iterations``: QP iterations; ``prep_ms`` / ``feedback_ms``: the two RTI phases as
    ``NMPC`` times them (preparation: linearize and build the QP before the estimate
    arrives; feedback: embed the estimate, solve the QP, clip, form the command).
    """
    mpc = NMPC(P, config, plan)
    figures: dict[str, list] = {"iterations": [], "prep_ms": [], "feedback_ms": []}

    def control(t: float, ekf: DisturbanceEKF) -> tuple[np.ndarray, float]:
        cmd = mpc.step(t, ekf.x, ekf.f_ext)
        figures["iterations"].append(cmd.qp_iterations)
        figures["prep_ms"].append(1e3 * cmd.prep_time_s)
        figures["feedback_ms"].append(1e3 * cmd.feedback_time_s)
        return cmd.mpc_input(), cmd.yaw_cmd

    return control, mpc, figures


def dompc_controller(config: ControllerConfig, plan, terminal: np.ndarray) -> tuple[Callable, dict]:
    """The same OCP in do-mpc: discrete RK4 model, Eq. 22 cost, bounds, soft state bounds, IPOPT."""
    import do_mpc

    N, dt = config.horizon, config.dt_s
    lim = P.mpc_limits
    wt = config.weights
    F = V.rk4_step(V.mpc_model(P), dt)
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", shape=(9, 1))
    u = model.set_variable("_u", "u", shape=(3, 1))
    x_ref = model.set_variable("_tvp", "x_ref", shape=(9, 1))
    u_ref = model.set_variable("_tvp", "u_ref", shape=(3, 1))
    yaw_cmd = model.set_variable("_tvp", "yaw_cmd", shape=(1, 1))
    f_ext = model.set_variable("_tvp", "f_ext", shape=(3, 1))
    model.set_rhs("x", F(x, u, ca.vertcat(f_ext, yaw_cmd)))
    model.setup()

    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = dt
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    q = ca.DM(np.r_[wt.position, wt.velocity, wt.attitude, 1e-6])
    r = ca.DM(np.r_[wt.thrust, wt.attitude_cmd])
    e = x - x_ref
    du = u - u_ref
    lterm = 0.5 * (ca.sum1(q * e**2) + ca.sum1(r * du**2))
    cy, sy = ca.cos(yaw_cmd), ca.sin(yaw_cmd)
    rz_t = ca.vertcat(ca.horzcat(cy, sy, 0), ca.horzcat(-sy, cy, 0), ca.horzcat(0, 0, 1))
    to_heading = ca.diagcat(rz_t, rz_t, ca.SX.eye(3))
    mterm = 0.5 * ca.mtimes([e.T, to_heading.T, ca.DM(terminal), to_heading, e])
    mpc.set_objective(mterm=mterm, lterm=lterm)
    mpc.set_rterm(u=np.zeros(3))
    tilt = math.radians(lim.tilt_max_deg)
    mpc.bounds["lower", "_u", "u"] = np.array([lim.thrust_min_mps2, -tilt, -tilt])
    mpc.bounds["upper", "_u", "u"] = np.array([lim.thrust_max_mps2, tilt, tilt])
    soft = {3: lim.vxy_max_mps, 4: lim.vxy_max_mps, 5: lim.vz_max_mps, 6: tilt, 7: tilt}
    for i, bound in soft.items():
        for sign, tag in ((1.0, "up"), (-1.0, "lo")):
            mpc.set_nl_cons(
                f"soft_{i}_{tag}", sign * x[i], ub=bound, soft_constraint=True, penalty_term_cons=wt.slack_l1
            )
    tvp = mpc.get_tvp_template()
    now = {"t": 0.0, "f": np.zeros(3)}
    ps, pi = V.PLANNER_STATE, V.PLANNER_INPUT
    x_idx = np.r_[np.arange(0, 3), np.arange(3, 6), np.arange(6, 9)]
    assert ps.sl("p") == slice(0, 3) and ps.sl("v") == slice(3, 6) and ps.sl("eta") == slice(6, 9)

    def tvp_fun(_t_do_mpc: float):
        times = np.minimum(now["t"] + np.arange(N + 1) * dt, plan.duration)
        xs, us = plan.sample_many(times)
        yaw = np.unwrap(us[:, pi.idx("yaw_cmd")])
        for k in range(N + 1):
            xr = xs[k, x_idx].copy()
            xr[8] = yaw[k]
            tvp["_tvp", k, "x_ref"] = xr
            tvp["_tvp", k, "u_ref"] = us[k, [pi.idx("thrust"), pi.idx("roll_cmd"), pi.idx("pitch_cmd")]]
            tvp["_tvp", k, "yaw_cmd"] = yaw[k]
            tvp["_tvp", k, "f_ext"] = now["f"]
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    stats = {"failures": 0, "iterations": []}
    first = {"done": False}

    def control(t: float, ekf: DisturbanceEKF) -> tuple[np.ndarray, float]:
        now["t"], now["f"] = t, ekf.f_ext
        x0 = ekf.x[:9].reshape(-1, 1)
        if not first["done"]:
            mpc.x0 = x0
            mpc.set_initial_guess()
            first["done"] = True
        u0 = np.asarray(mpc.make_step(x0), dtype=float).ravel()
        st = mpc.solver_stats
        if not st.get("success", False):
            stats["failures"] += 1
        stats["iterations"].append(int(st.get("iter_count", 0)))
        _, us = plan.sample(min(t, plan.duration))
        return u0, float(us[pi.idx("yaw_cmd")])

    return control, stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="closed-loop length for the RTI [s]")
    ap.add_argument("--dompc-duration", type=float, default=60.0, help="closed-loop length for do-mpc [s]")
    ap.add_argument("--no-dompc", action="store_true", help="skip the do-mpc comparison")
    ap.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="RTI runs per variant; the one with the lowest median is reported",
    )
    ap.add_argument(
        "--dompc-repeat",
        type=int,
        default=3,
        help="do-mpc runs; the one with the lowest median is reported (as for the RTI)",
    )
    args = ap.parse_args()

    plan = make_plan()
    print(f"reference: plan of {plan.duration:.1f} s ({plan.status}); plant force {F_TRUE.tolist()} N")
    results: dict[str, object] = {
        "machine": {
            "python": platform.python_version(),
            "casadi": ca.__version__,
            "note": "shared 2-core VM",
        },
        "loop": {"rate_hz": 1 / DT, "duration_s": args.duration, "force_n": F_TRUE.tolist()},
    }
    for name, cfg in (
        ("rti_hpipm", ControllerConfig()),  # default: JIT-compiled, the Riccati recursion first
        ("rti_hpipm_only", ControllerConfig(riccati_first=False)),  # HPIPM solves every QP
        ("rti_hpipm_nojit", ControllerConfig(jit=False)),
    ):
        runs = []
        for _ in range(args.repeat):  # fresh controller per run; the least disturbed run is reported
            control, mpc, iters = rti_controller(cfg, plan)
            runs.append((closed_loop(control, plan, args.duration, jit=cfg.jit), mpc, iters))
        res, mpc, figs = min(runs, key=lambda r: r[0]["p50_ms"])
        iters = figs["iterations"]
        res = dict(
            res,
            all_runs_p50_ms=[r[0]["p50_ms"] for r in runs],
            all_runs_p99_ms=[r[0]["p99_ms"] for r in runs],
        )
        res.update(
            build_time_s=mpc.build_time_s,
            jit=mpc.jit_active,
            qp_backend=mpc.qp_backend,
            qp_iterations_median=float(np.median(iters)),
            qp_iterations_max=int(max(iters)),
            qp_failures=mpc.stats.qp_failures,
            fallbacks=mpc.stats.fallbacks,
            reinits=mpc.stats.reinits,
            nmpc_only_ms=mpc.stats.solve_time_ms(),
            prep_p50_ms=float(np.percentile(figs["prep_ms"], 50)),
            prep_p99_ms=float(np.percentile(figs["prep_ms"], 99)),
            feedback_p50_ms=float(np.percentile(figs["feedback_ms"], 50)),
            feedback_p99_ms=float(np.percentile(figs["feedback_ms"], 99)),
            # hpipm-riccati: the QPs the recursion solved (no bound binding) and those HPIPM solved
            riccati_steps=mpc.stats.riccati_steps,
            steps=mpc.stats.steps,
        )
        results[name] = res
        print(
            f"{name:14s} EKF+RTI per step: p50 {res['p50_ms']:.3f} ms  p99 {res['p99_ms']:.3f} ms  "
            f"max {res['max_ms']:.3f} ms (CPU p50 {res['cpu_p50_ms']:.3f} p99 {res['cpu_p99_ms']:.3f} ms) "
            f"| tracking RMS {100 * res['tracking_rms_m']:.2f} cm "
            f"(max {100 * res['tracking_max_m']:.1f} cm) | QP failures {res['qp_failures']}, "
            f"{res['qp_backend']} median {res['qp_iterations_median']:.0f} it"
        )
        print(
            f"{'':14s} p50 of the {args.repeat} runs: "
            + ", ".join(f"{v:.3f}" for v in res["all_runs_p50_ms"])
        )
        print(
            f"{'':14s} NMPC phases: preparation p50 {res['prep_p50_ms']:.3f} ms (p99 {res['prep_p99_ms']:.3f}), "
            f"feedback p50 {res['feedback_p50_ms']:.3f} ms (p99 {res['feedback_p99_ms']:.3f}; target <= 0.15 ms)"
        )
    runs_t = [tracker_loop(ControllerConfig(), plan, args.duration) for _ in range(args.repeat)]
    res_t, _ = min(runs_t, key=lambda r: r[0]["p50_ms"])
    res_t = dict(res_t, all_runs_p50_ms=[r[0]["p50_ms"] for r in runs_t])
    results["tracker"] = res_t
    print(
        f"{'Tracker':14s} update per step: p50 {res_t['p50_ms']:.3f} ms  p99 {res_t['p99_ms']:.3f} ms  "
        f"max {res_t['max_ms']:.3f} ms (CPU p50 {res_t['cpu_p50_ms']:.3f} p99 {res_t['cpu_p99_ms']:.3f} ms) "
        f"| tracking RMS {100 * res_t['tracking_rms_m']:.2f} cm | p99/p50 {res_t['p99_ms'] / res_t['p50_ms']:.2f}"
    )
    rti = results.get("rti_hpipm")
    targets = {"p50_ms": 1.0, "p99_ms": 2.5, "feedback_p50_ms": 0.15}
    if isinstance(rti, dict):
        results["targets"] = {k: {"target": v, "met": rti[k] <= v} for k, v in targets.items()}

    if not args.no_dompc:
        try:
            import do_mpc  # noqa: F401
        except ImportError:
            print("do-mpc not installed (pip install -e '.[bench]'): comparison skipped")
        else:
            cfg = ControllerConfig()
            ref_mpc = NMPC(P, cfg, plan)
            runs = []
            for _ in range(args.dompc_repeat):  # fresh controller per run, best median: as for the RTI
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    control, stats = dompc_controller(cfg, plan, ref_mpc.terminal_weight)
                runs.append((closed_loop(control, plan, args.dompc_duration), stats))
            res, stats = min(runs, key=lambda r: r[0]["p50_ms"])
            res = dict(res, all_runs_p50_ms=[r[0]["p50_ms"] for r in runs])
            res.update(
                solver_failures=stats["failures"],
                ipopt_iterations_median=float(np.median(stats["iterations"])),
            )
            results["do_mpc_ipopt"] = res
            print(
                f"{'do-mpc/IPOPT':14s} EKF+NLP per step: p50 {res['p50_ms']:.2f} ms  p99 {res['p99_ms']:.2f} ms  "
                f"max {res['max_ms']:.2f} ms (CPU p50 {res['cpu_p50_ms']:.2f} ms) "
                f"| tracking RMS {100 * res['tracking_rms_m']:.2f} cm "
                f"| IPOPT failures {res['solver_failures']}, median {res['ipopt_iterations_median']:.0f} it"
            )
            if isinstance(rti, dict):
                ratio = res["p50_ms"] / rti["p50_ms"]
                results["speedup_p50"] = ratio
                results["speedup_cpu_p50"] = res["cpu_p50_ms"] / rti["cpu_p50_ms"]
                results["targets"]["speedup_p50"] = {"target": 30.0, "met": ratio >= 30.0}  # type: ignore[index]
                tr = results["tracker"]
                assert isinstance(tr, dict)
                results["tracker_speedup_p50"] = res["p50_ms"] / tr["p50_ms"]
                results["targets"]["tracker_speedup_p50"] = {  # type: ignore[index]
                    "target": 120.0,
                    "met": results["tracker_speedup_p50"] >= 120.0,
                }
                results["targets"]["tracker_p99_over_p50"] = {  # type: ignore[index]
                    "target": 1.5,
                    "met": tr["p99_ms"] <= 1.5 * tr["p50_ms"],
                }
                print(
                    f"speed-up of Tracker.update over do-mpc/IPOPT (median step): "
                    f"{results['tracker_speedup_p50']:.1f}x (target >= 120x); Tracker p99/p50 "
                    f"{tr['p99_ms'] / tr['p50_ms']:.2f} (target <= 1.5)"
                )
                print(
                    f"speed-up of the RTI over do-mpc/IPOPT (median step): {ratio:.1f}x wall, "
                    f"{results['speedup_cpu_p50']:.1f}x CPU (target >= 30x); "
                    f"tracking RMS {100 * rti['tracking_rms_m']:.2f} cm vs {100 * res['tracking_rms_m']:.2f} cm"
                )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2) + "\n")
    tmp.replace(OUT)
    print(f"wrote {OUT.relative_to(OUT.parents[1])}  (note: timings on a shared machine are noisy)")


if __name__ == "__main__":
    main()
