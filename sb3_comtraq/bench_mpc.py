"""MPC solve latency per backend and horizon, on one shared closed-loop sequence.

The sequence: a curving reference (straights and arcs of radius 0.5 m, waypoints 0.025 m apart),
tracked from rest by the default MPC while the plant slips with the paper's heading noise
(15 deg per step); the MPC is fed the true state. Every backend and horizon then solves the same
states and references in the same order (each warm-starting from its own previous plan), so the
latencies compare pair by pair. The first solve after the reset (which iterates the
linearisation) is reported apart (``first_ms``) and left out of the percentiles.

BLAS is limited to one thread while timing (``threadpoolctl``, when installed): the problems are
tiny, and on a loaded 2-core machine a second OpenBLAS thread made SLSQP up to 3x slower and its
timings erratic.

Run ``python -m sb3_comtraq.bench_mpc`` to print the table.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

from sb3_comtraq.dynamics import VehicleParams, step
from sb3_comtraq.mpc import MPC, MPCConfig

__all__ = ["closed_loop_sequence", "curving_reference", "mpc_latency_table"]


def curving_reference(n_waypoints: int, spacing_m: float = 0.025, radius_m: float = 0.5) -> np.ndarray:
    """Waypoints of a path alternating straights and left / right arcs.

    :param n_waypoints: number of waypoints
    :param spacing_m: distance between consecutive waypoints [m]
    :param radius_m: radius of the arcs [m]
    :return: shape (n_waypoints, 2) [m]
    """
    s = np.arange(n_waypoints) * spacing_m
    arc = 0.5 * np.pi * radius_m  # quarter turns
    period = 2.0 * (arc + 0.5)  # 0.5 m straight, left quarter turn, 0.5 m straight, right quarter turn
    phase = s % period
    kappa = np.where((phase >= 0.5) & (phase < 0.5 + arc), 1.0 / radius_m, 0.0)
    kappa = np.where(phase >= 1.0 + arc, -1.0 / radius_m, kappa)
    heading = np.concatenate(([0.0], np.cumsum(kappa[:-1] * spacing_m)))
    steps = spacing_m * np.column_stack((np.cos(heading[:-1]), np.sin(heading[:-1])))
    return np.vstack((np.zeros(2), np.cumsum(steps, axis=0)))


def closed_loop_sequence(
    n_steps: int, seed: int = 0, slip_std_rad: float = float(np.deg2rad(15.0)), vehicle: VehicleParams = VehicleParams()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States met by the default MPC tracking :func:`curving_reference` under heading slip.

    :param n_steps: number of MPC solves in the sequence
    :param seed: seed of the slip draws
    :param slip_std_rad: standard deviation of the per-step heading slip [rad]
    :param vehicle: physical parameters
    :return: ``(path, states, ref_index)``: the waypoints (N, 2), the states (n_steps, 4) and, per
        state, the index of the waypoint the first predicted state should reach
    """
    rng = np.random.default_rng(seed)
    horizon = MPCConfig().horizon
    path = curving_reference(n_steps + 1)
    mpc = MPC(MPCConfig(), vehicle)
    state = np.array([0.0, 0.0, 0.0, 0.0])
    states = np.empty((n_steps, 4))
    ref_index = np.arange(1, n_steps + 1)
    for k in range(n_steps):
        states[k] = state
        control = mpc.solve(state, _window(path, ref_index[k], horizon)).control
        state = step(state, control, rng.normal(0.0, slip_std_rad), vehicle)
    return path, states, ref_index


def _window(path: np.ndarray, first: int, horizon: int) -> np.ndarray:
    """Reference of the H predicted states, the goal repeated past the end."""
    return path[np.minimum(np.arange(first, first + horizon), len(path) - 1)]


def _one_blas_thread() -> contextlib.AbstractContextManager:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _time_backend(backend: str, horizon: int, states: np.ndarray, refs: list[np.ndarray]) -> tuple[np.ndarray, int]:
    mpc = MPC(MPCConfig(horizon=horizon, backend=backend))
    mpc.reset()
    times_s = np.empty(len(states))
    failures = 0
    for i, (state, ref) in enumerate(zip(states, refs)):
        t0 = time.perf_counter()
        result = mpc.solve(state, ref)
        times_s[i] = time.perf_counter() - t0
        failures += result.failed
    return times_s, failures


def mpc_latency_table(
    horizons: tuple[int, ...] = (5, 10, 20),
    backends: tuple[str, ...] = ("cvxpy", "fast", "slsqp"),
    n_solves: int = 300,
    seed: int = 0,
    slsqp_n_solves: int = 50,
) -> list[dict]:
    """Solve latency per backend and horizon on one closed-loop sequence.

    :param horizons: MPC horizons to measure
    :param backends: backends to measure (see :data:`sb3_comtraq.mpc.BACKENDS`)
    :param n_solves: solves per backend and horizon
    :param seed: seed of the closed-loop sequence
    :param slsqp_n_solves: solves for ``"slsqp"`` (slow), a prefix of the same sequence
    :return: one row per (horizon, backend): ``horizon``, ``backend``, ``n_solves``, ``p50_ms``,
        ``p99_ms``, ``mean_ms``, ``max_ms`` (solves 2..n), ``first_ms`` (the solve after reset),
        ``failures``; the ``fast`` rows add ``speedup_vs_<backend>`` (ratio of p50s) and
        ``paired_speedup_vs_<backend>`` (median over the shared states of the per-state time
        ratio), the other rows hold None there
    """
    if n_solves < 2 or slsqp_n_solves < 2:
        raise ValueError(f"n_solves and slsqp_n_solves must be >= 2, got {n_solves} and {slsqp_n_solves}")
    path, states, ref_index = closed_loop_sequence(n_solves, seed)
    with _one_blas_thread():
        rows = _measure(horizons, backends, n_solves, slsqp_n_solves, path, states, ref_index)
    return rows


def _measure(
    horizons: tuple[int, ...],
    backends: tuple[str, ...],
    n_solves: int,
    slsqp_n_solves: int,
    path: np.ndarray,
    states: np.ndarray,
    ref_index: np.ndarray,
) -> list[dict]:
    """The timing loops of :func:`mpc_latency_table`."""
    rows: list[dict] = []
    for horizon in horizons:
        refs = [_window(path, i, horizon) for i in ref_index]
        times: dict[str, np.ndarray] = {}
        for backend in backends:
            n = min(n_solves, slsqp_n_solves) if backend == "slsqp" else n_solves
            times_s, failures = _time_backend(backend, horizon, states[:n], refs[:n])
            times[backend] = times_s
            steady_ms = 1e3 * times_s[1:]
            rows.append(
                {
                    "horizon": horizon,
                    "backend": backend,
                    "n_solves": n,
                    "p50_ms": float(np.percentile(steady_ms, 50)),
                    "p99_ms": float(np.percentile(steady_ms, 99)),
                    "mean_ms": float(steady_ms.mean()),
                    "max_ms": float(steady_ms.max()),
                    "first_ms": float(1e3 * times_s[0]),
                    "failures": int(failures),
                }
            )
        horizon_rows = [r for r in rows if r["horizon"] == horizon]
        for row in horizon_rows:
            for other in ("slsqp", "cvxpy"):
                speedup = paired = None
                if row["backend"] == "fast" and other in times and "fast" in times:
                    other_row = next(r for r in horizon_rows if r["backend"] == other)
                    speedup = other_row["p50_ms"] / row["p50_ms"]
                    n = min(len(times[other]), len(times["fast"]))
                    paired = float(np.median(times[other][1:n] / times["fast"][1:n]))
                row[f"speedup_vs_{other}"] = speedup
                row[f"paired_speedup_vs_{other}"] = paired
    return rows


def format_table(rows: list[dict]) -> str:
    """The rows of :func:`mpc_latency_table` as a Markdown table."""
    head = "| H | backend | n | p50 [ms] | p99 [ms] | mean [ms] | first [ms] | failures | fast speedup (p50 / paired) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        speed = ""
        if r["backend"] == "fast":
            parts = [
                f"vs {o}: {r[f'speedup_vs_{o}']:.1f}x / {r[f'paired_speedup_vs_{o}']:.1f}x"
                for o in ("slsqp", "cvxpy")
                if r.get(f"speedup_vs_{o}") is not None
            ]
            speed = "; ".join(parts)
        lines.append(
            f"| {r['horizon']} | {r['backend']} | {r['n_solves']} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | "
            f"{r['mean_ms']:.3f} | {r['first_ms']:.2f} | {r['failures']} | {speed} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Print the latency table (``python -m sb3_comtraq.bench_mpc``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--backends", nargs="+", default=["cvxpy", "fast", "slsqp"])
    parser.add_argument("--n-solves", type=int, default=300)
    parser.add_argument("--slsqp-n-solves", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rows = mpc_latency_table(tuple(args.horizons), tuple(args.backends), args.n_solves, args.seed, args.slsqp_n_solves)
    print(format_table(rows))


if __name__ == "__main__":
    main()
