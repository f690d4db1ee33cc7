"""Speed and accuracy of attclf.qp against qpth, proxsuite, cvxpylayers and Clarabel.

Four tables. The first is the att-CLF QP; the second random dense QPs with n = 10 variables and
m = 20 rows, past the enumeration's limit, which attclf.qp solves by its interior-point path
(``path="auto"`` picks it), against qpth and cvxpylayers. The third times the interior-point
path against Clarabel's own Python API (one ``DefaultSolver`` per problem, its default
settings and tolerances 1e-10) at several sizes; the fourth counts, per hard problem family
(``attclf.qp._problems``: random, clustered rows, near-degenerate, redundant equalities, nearly
parallel rows; 1 000 problems each, n = 10, m = 20), the problems each solver did not solve
and the largest relative KKT residual of the answers (``attclf.qp._checks.kkt_residual``,
Clarabel's from its own multipliers).

The att-CLF problem is the project's CLF-QP (paper eq. 3): z = (u_a, u_omega, slack), n = 3 variables,
m = 5 rows (relaxed CLF row and the box |u_a| <= 7, |u_omega| <= 1), built from random
lane-keeping states with attclf.clf. One thread, float64; median time
of repeated calls, the solvers alternating in ROUNDS rounds per cell so that the machine's
drifting speed hits them alike. "wrong" counts problems (out of N_CHECK) with
max |z - z_clarabel| > 1e-4. "attclf.qp (tensor path)" is our solver with path="tensor": the
batched torch code that runs on a GPU (the default on the CPU is the compiled kernel).

    .venv/bin/python benchmarks/bench_qp.py            # both tables
    .venv/bin/python benchmarks/bench_qp.py --large    # only the n=10, m=20 table
    .venv/bin/python benchmarks/bench_qp.py --ipm      # only the Clarabel tables
"""

from __future__ import annotations

import argparse
import time
import warnings

import clarabel
import numpy as np
import scipy.sparse as sp
import torch

from attclf.clf import clf_qp_problem, lane_keeping_clf
from attclf.control.clf_qp import speed_reference
from attclf.dynamics import VehicleParams
from attclf.qp import solve_qp, solve_qp_full
from attclf.qp._checks import kkt_residual
from attclf.qp._problems import FAMILIES

BATCHES = (1, 50, 1024)
LARGE = (10, 20)  # n, m of the second table
LARGE_BATCHES = (1, 256)
LARGE_CHECK = 100
N_CHECK = 1000
WRONG_TOL = 1e-4
CVXPYLAYERS_MAX_BATCH = 50  # ~1 s per batch-1024 call: too slow to time repeatedly
ROUNDS = 5  # solvers alternate round by round within each cell


def att_clf_problems(B: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Random lane-keeping states -> the CLF-QP matrices (Q, p, G, h), float64."""
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    x = torch.stack([torch.zeros(B, dtype=torch.float64), u(-1.5, 1.5, B), u(-0.3, 0.3, B),
                     u(5, 12, B), u(-0.3, 0.3, B)], -1)
    params = VehicleParams()
    terms = lane_keeping_clf(x, u(-0.1, 0.1, B), u(0.2, 3, B), u(0.2, 3, B), u(0.2, 3, B), params)
    u_ref = speed_reference(x[:, 3], v_target=8.0, k_v=1.0, params=params)
    u_ref = torch.where(torch.rand(B, 1, generator=g) < 0.5, u_ref, torch.zeros_like(u_ref))
    return tuple(t.detach().contiguous() for t in clf_qp_problem(terms, u_ref, eps=1.0, params=params))


def clarabel_reference(Q, p, G, h) -> np.ndarray:
    out = []
    for Qi, pi, Gi, hi in zip(*(t.numpy() for t in (Q, p, G, h))):
        for equilibrate in (True, False):  # default equilibration stalls on a few of these
            s = clarabel.DefaultSettings()
            s.verbose, s.equilibrate_enable = False, equilibrate
            s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-10
            sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(Qi)), pi, sp.csc_matrix(Gi), hi,
                                         [clarabel.NonnegativeConeT(len(hi))], s).solve()
            if str(sol.status) == "Solved":
                break
        assert str(sol.status) == "Solved", sol.status
        out.append(sol.x)
    return np.array(out)


# --------------------------------------------------------------------------- solvers


def ours(Q, p, G, h):
    return solve_qp(Q, p, G, h)


def ours_tensor_path(Q, p, G, h):
    """attclf.qp's batched torch path, the one a GPU runs."""
    return solve_qp(Q, p, G, h, path="tensor")


def random_problems(B: int, seed: int, n: int, m: int) -> tuple[torch.Tensor, ...]:
    """Random dense feasible QPs: Q = L L' + 0.1 I, rows with a known interior point."""
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    Q = L @ L.mT + 0.1 * torch.eye(n, dtype=torch.float64)
    p = 2 * torch.randn(B, n, generator=g, dtype=torch.float64)
    G = torch.randn(B, m, n, generator=g, dtype=torch.float64)
    h = (G @ torch.randn(B, n, 1, generator=g, dtype=torch.float64))[..., 0] + torch.rand(B, m, generator=g, dtype=torch.float64)
    return Q, p, G, h


def make_qpth():
    from qpth.qp import QPFunction

    # verbose=-1 silences qpth's "inaccurate solution" warnings; we count wrong answers instead.
    fn = QPFunction(verbose=-1, check_Q_spd=False)
    empty = torch.Tensor().double()
    return lambda Q, p, G, h: fn(Q, p, G, h, empty, empty)


def make_proxsuite():
    from proxsuite.torch.qplayer import QPFunction

    # The default rho/mu_backward = 1e-6 give visibly wrong gradients; 1e-9 matches ours.
    fn = QPFunction(eps=1e-9, rho_backward=1e-9, mu_backward=1e-9)
    empty = torch.Tensor().double()

    def solve(Q, p, G, h):
        lower = torch.full_like(h, -1e20)
        return fn(Q, p, empty, empty, G, lower, h)[0]

    return solve


def make_cvxpylayers(n: int = 3, m: int = 5):
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    z = cp.Variable(n)
    L, p, G, h = cp.Parameter((n, n)), cp.Parameter(n), cp.Parameter((m, n)), cp.Parameter(m)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L @ z) + p @ z), [G @ z <= h])
    layer = CvxpyLayer(prob, parameters=[L, p, G, h], variables=[z])
    # Q = L'L with L = chol(Q)' keeps the problem DPP; the factorisation is part of the cost.
    # Its default SCS is both slower and less accurate here (43/200 wrong vs 4/200).
    args = {"solve_method": "Clarabel"}
    return lambda Q, p, G, h: layer(torch.linalg.cholesky(Q).mT, p, G, h, solver_args=args)[0]


# --------------------------------------------------------------------------- timing


def make_run(solve, B: int, backward: bool, problems=att_clf_problems):
    """One timed call of ``solve`` on a batch of ``B`` problems (with a backward pass)."""
    args = problems(B, seed=B)
    if backward:
        args = tuple(a.clone().requires_grad_() for a in args)
        w = torch.randn(B, args[1].shape[1], dtype=torch.float64)

        def run() -> None:
            with torch.enable_grad():
                (solve(*args) * w).sum().backward()
    else:
        def run() -> None:
            with torch.no_grad():
                solve(*args)
    return run


def time_cell(runs: dict, rounds: int = ROUNDS) -> dict[str, float]:
    """Median ms per call of every solver's ``run``, measured in alternating rounds so that
    the machine's speed drifting during the benchmark hits every solver alike."""
    reps = {}
    for name, run in runs.items():
        first = time.perf_counter()
        run()  # warm-up, and the size of a round
        reps[name] = int(np.clip(0.5 / rounds / max(time.perf_counter() - first, 1e-5), 3, 100))
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            for _ in range(reps[name]):
                t0 = time.perf_counter()
                run()
                times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def count_wrong(solve, args, ref) -> int:
    with torch.no_grad():
        z = solve(*args).numpy()
    return int((~(np.abs(z - ref).max(1) <= WRONG_TOL)).sum())


def table(title: str, solvers: dict, problems, batches, check, skip) -> None:
    """Time every solver at every batch size, forward and forward+backward, and print the
    table with ratios to the first solver."""
    ref = clarabel_reference(*check)
    wrong = {name: count_wrong(solve, check, ref) for name, solve in solvers.items()}
    base_name = next(iter(solvers))
    cells: dict[tuple[bool, int], dict[str, float]] = {}
    for backward in (False, True):
        for B in batches:
            runs = {name: make_run(solve, B, backward, problems) for name, solve in solvers.items() if not skip(name, B)}
            cells[(backward, B)] = time_cell(runs)
    rows = []
    for name in solvers:
        row = [name]
        for backward in (False, True):
            for B in batches:
                t = cells[(backward, B)].get(name)
                base = cells[(backward, B)][base_name]
                row.append("skipped" if t is None else f"{t:.3f}" if name == base_name else f"{t:.3f} ({t / base:.1f}x)")
        rows.append([*row, f"{wrong[name]}/{len(ref)}"])
    head = ["solver"] + [f"{'fwd+bwd' if bw else 'fwd'} B={B}" for bw in (False, True) for B in batches]
    head.append(f"wrong (>{WRONG_TOL:g})")
    print(f"{title}, float64, 1 thread, median ms (ratio to {base_name}); torch {torch.__version__}")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, ["-" * w for w in widths], *rows]:
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)))
    print()


def others(makers) -> dict:
    out = {}
    for name, make in makers:
        try:
            out[name] = make()
        except Exception as exc:  # an optional dependency missing or broken: say so, go on
            print(f"{name}: unavailable ({type(exc).__name__}: {exc})")
    return out


# --------------------------------------------------------------------------- against Clarabel

IPM_SIZES = ((3, 5), (10, 20), (20, 40), (40, 80))
IPM_BATCHES = (1, 256)
FAMILY_SIZE, FAMILY_COUNT = (10, 20), 1000


def clarabel_solve(Q: np.ndarray, p: np.ndarray, G: np.ndarray, h: np.ndarray, A: np.ndarray, b: np.ndarray,
                   tol: float = 1e-10) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """One problem by Clarabel's Python API: ``(status, z, lam, nu)`` (rows ``[A; G]``, the zero
    cone first)."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = tol
    q = len(b)
    cones = ([clarabel.ZeroConeT(q)] if q else []) + [clarabel.NonnegativeConeT(len(h))]
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(Q)), p, sp.csc_matrix(np.vstack([A, G])), np.concatenate([b, h]),
                                 cones, s).solve()
    y = np.asarray(sol.z)
    return str(sol.status), np.asarray(sol.x), y[q:], y[:q]


def clarabel_batch(Q, p, G, h, A, b) -> list:
    return [clarabel_solve(*(x[i] for x in (Q, p, G, h, A, b))) for i in range(len(Q))]


def ipm_speed_table() -> None:
    """Median ms per call, ours (``path="auto"``, no gradients) and Clarabel (a loop over the
    batch), alternating by rounds as in :func:`time_cell`."""
    rows = []
    for n, m in IPM_SIZES:
        row = [f"n={n}, m={m}"]
        for B in IPM_BATCHES:
            args = FAMILIES["random"](B, n, m, seed=B)
            arrays = [x.numpy() for x in args]

            def ours_run(args=args) -> None:
                with torch.no_grad():
                    solve_qp(*args, path="ipm")

            cell = time_cell({"ours": ours_run, "clarabel": lambda arrays=arrays: clarabel_batch(*arrays)})
            row += [f"{cell['ours']:.3f}", f"{cell['clarabel']:.3f}", f"{cell['clarabel'] / cell['ours']:.2f}x"]
        rows.append(row)
    head = ["size"] + [f"{w} B={B}" for B in IPM_BATCHES for w in ("ours", "Clarabel", "Clarabel/ours")]
    print(f"interior point (path='ipm') vs Clarabel {clarabel.__version__} (Python API, loop over the batch), "
          f"float64, 1 thread, median ms; torch {torch.__version__}")
    _print_table(head, rows)


def family_table() -> None:
    """Per family: problems not solved and the largest relative KKT residual, both solvers."""
    n, m = FAMILY_SIZE
    rows = []
    for name, make in FAMILIES.items():
        args = make(FAMILY_COUNT, n, m, seed=2026)
        t0 = time.perf_counter()
        with torch.no_grad():
            sol = solve_qp_full(*args, path="ipm", on_failure="report")
        ours_s = time.perf_counter() - t0
        arrays = [x.numpy() for x in args]
        t0 = time.perf_counter()
        found = clarabel_batch(*arrays)
        clarabel_s = time.perf_counter() - t0
        solved = np.array([st == "Solved" for st, *_ in found])
        z, lam, nu = (torch.from_numpy(np.stack([f[k] for f in found])) for k in (1, 2, 3))
        res_c = kkt_residual(*args[:4], z, lam, args[4], args[5], nu)
        diff = (sol.z - z).abs().amax(1)
        rows.append([name, f"{int((~sol.ok).sum())}/{FAMILY_COUNT}", f"{float(sol.residual.max()):.1e}",
                     f"{1e3 * ours_s:.0f}", f"{int((~solved).sum())}/{FAMILY_COUNT}",
                     f"{float(res_c.max()):.1e}", f"{1e3 * clarabel_s:.0f}", f"{float(diff.max()):.1e}"])
    head = ["family", "ours failed", "ours max residual", "ours ms (batch)", "Clarabel not Solved",
            "Clarabel max residual", "Clarabel ms (loop)", "max |z - z_Clarabel|"]
    print(f"hard families, n={n}, m={m}, {FAMILY_COUNT} problems each: failures and relative KKT residuals")
    _print_table(head, rows)


def _print_table(head: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, ["-" * w for w in widths], *rows]:
        print(" | ".join(c.ljust(w) for c, w in zip(r, widths)))
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--large", action="store_true", help="only the n=10, m=20 table")
    parser.add_argument("--ipm", action="store_true", help="only the tables against Clarabel")
    opts = parser.parse_args()
    large_only = opts.large
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    if opts.ipm:
        ipm_speed_table()
        family_table()
        return
    if not large_only:
        solvers = {"attclf.qp": ours, "attclf.qp (tensor path)": ours_tensor_path}
        solvers |= others((("qpth", make_qpth), ("proxsuite", make_proxsuite), ("cvxpylayers", make_cvxpylayers)))
        table("att-CLF QP (n=3, m=5)", solvers, att_clf_problems, BATCHES, att_clf_problems(N_CHECK, seed=12345),
              lambda name, B: name == "cvxpylayers" and B > CVXPYLAYERS_MAX_BATCH)
    n, m = LARGE
    solvers = {"attclf.qp (interior point)": ours}
    solvers |= others((("qpth", make_qpth), ("cvxpylayers", lambda: make_cvxpylayers(n, m))))
    table(f"random dense QP (n={n}, m={m})", solvers, lambda B, seed: random_problems(B, seed, n, m), LARGE_BATCHES,
          random_problems(LARGE_CHECK, 12345, n, m), lambda name, B: name == "cvxpylayers" and B > CVXPYLAYERS_MAX_BATCH)
    if not large_only:
        ipm_speed_table()
        family_table()


if __name__ == "__main__":
    main()
