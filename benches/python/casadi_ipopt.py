#!/usr/bin/env python3
"""CasADi + IPOPT on the reference NMPC problems (the paper's toolchain).

Solves every instance of a file in the `instances.json` format with the formulation of
`shared/bench/reference_problem.md`: multiple shooting, SX, exact Hessian, MUMPS, tol 1e-6,
the cold start of the protocol. The problem is built once per stage and re-used with
parameters; the time is measured around the solve call only. Writes one JSON record per
instance (status, iterations, objective, max constraint violation, solve time, trajectory).

With --warm, an instance that carries `warm_x0` (the compare harness writes it: the state one
step later on the exact model) is solved once more from there, warm-started with the cold
solution shifted by one stage, primal and multipliers (IPOPT's warm_start_init_point, a second
solver object built once per stage); those records have mode "warm".

With --closed-loop S, every instance is also run as an MPC for S periods from its x0 on the
exact model (one RK4 step with the first control), each period's solve warm-started like the
warm step from the previous period's solution; the periods t = 0..S (0: the cold solve at x0)
go to the output's "loop" list (name, stage, t, status, success, iterations, solve_time_us,
u0: the first control; saturated to the input bounds, a non-finite one 0, it moves x_t to
x_{t+1}).

    python3 casadi_ipopt.py --instances FILE [--horizon N] [--json OUT] [--limit K] [--warm]
        [--repeat R] [--closed-loop S]
"""

import argparse
import json
import math
import statistics
import sys
import time

import casadi as ca

DT = 0.1
OBSTACLES = 8
OBSTACLE_RATE = 0.3
FOV_RATE = 0.3
FOV_HALF_ANGLE = math.radians(35.0)
FOV_EPS = 1e-3
FOV_SLACK_WEIGHT = 1000.0
TERMINAL_WEIGHTS = (100.0, 100.0, 50.0)
CONTROL_WEIGHTS = (1.0, 1.0)
SPEED_BOUNDS = {"approach": (-0.3, 1.0), "dock": (-0.2, 0.4)}


def rk4(x, u):
    def f(z):
        return ca.vertcat(u[0] * ca.cos(z[2]), u[0] * ca.sin(z[2]), u[1])

    k1 = f(x)
    k2 = f(x + DT / 2 * k1)
    k3 = f(x + DT / 2 * k2)
    k4 = f(x + DT * k3)
    return x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def h_obstacle(x, o):
    return (x[0] - o[0]) ** 2 + (x[1] - o[1]) ** 2 - o[2] ** 2


def h_view(x, t):
    dx = t[0] - x[0]
    dy = t[1] - x[1]
    along = dx * ca.cos(x[2]) + dy * ca.sin(x[2])
    return along / ca.sqrt(dx**2 + dy**2 + FOV_EPS**2) - math.cos(FOV_HALF_ANGLE)


class Problem:
    """One stage's NLP, built once; solved per instance with parameters."""

    def __init__(self, stage, n):
        self.stage, self.n = stage, n
        dock = stage == "dock"
        X = ca.SX.sym("X", 3, n + 1)
        U = ca.SX.sym("U", 2, n)
        D = ca.SX.sym("D", n) if dock else ca.SX.sym("D", 0)
        P = ca.SX.sym("P", 3 + 3 + 3 * OBSTACLES + 2)
        x0, goal = P[0:3], P[3:6]
        obstacles = [P[6 + 3 * i : 9 + 3 * i] for i in range(OBSTACLES)]
        target = P[6 + 3 * OBSTACLES :]
        e = X[:, n] - goal
        cost = 0.5 * sum(TERMINAL_WEIGHTS[i] * e[i] ** 2 for i in range(3))
        g, lbg, ubg = [X[:, 0] - x0], [0.0] * 3, [0.0] * 3
        for k in range(n):
            u = U[:, k]
            cost += 0.5 * (CONTROL_WEIGHTS[0] * u[0] ** 2 + CONTROL_WEIGHTS[1] * u[1] ** 2)
            g.append(X[:, k + 1] - rk4(X[:, k], u))
            lbg += [0.0] * 3
            ubg += [0.0] * 3
            for o in obstacles:
                hk, hn = h_obstacle(X[:, k], o), h_obstacle(X[:, k + 1], o)
                g.append(hn - hk + OBSTACLE_RATE * hk)
                lbg.append(0.0)
                ubg.append(math.inf)
            if dock:
                hk, hn = h_view(X[:, k], target), h_view(X[:, k + 1], target)
                g.append(hn - hk + FOV_RATE * hk - D[k])
                lbg.append(0.0)
                ubg.append(math.inf)
                cost += FOV_SLACK_WEIGHT * D[k] ** 2
        w = ca.vertcat(ca.vec(X), ca.vec(U), D)
        v_lb, v_ub = SPEED_BOUNDS[stage]
        self.lbw = [-math.inf] * (3 * (n + 1)) + [v_lb, -1.0] * n + [-math.inf] * D.shape[0]
        self.ubw = [math.inf] * (3 * (n + 1)) + [v_ub, 1.0] * n + [math.inf] * D.shape[0]
        self.lbg, self.ubg = lbg, ubg
        self.nd = D.shape[0]
        nlp = {"x": w, "f": cost, "g": ca.vertcat(*g), "p": P}
        opts = {
            "ipopt.tol": 1e-6,
            "ipopt.linear_solver": "mumps",
            "ipopt.hessian_approximation": "exact",
            "ipopt.print_level": 0,
            "ipopt.max_iter": 3000,
            "print_time": False,
        }
        self.solver = ca.nlpsol("solver", "ipopt", nlp, opts)
        self.nlp, self.opts = nlp, opts
        self.warm_solver = None
        self.model = None

    def warm(self):
        """The solver object of the warm-started step (built once, on first use)."""
        if self.warm_solver is None:
            opts = dict(self.opts)
            opts.update({
                "ipopt.warm_start_init_point": "yes",
                "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.mu_init": 1e-4,
            })
            self.warm_solver = ca.nlpsol("warm", "ipopt", self.nlp, opts)
        return self.warm_solver

    def shift(self, w, lam_x, lam_g, x1):
        """Shifts a solution (primal and multipliers) by one stage; x_0 becomes x1."""
        n, nd = self.n, self.nd
        off = 3 * (n + 1)
        X = [w[3 * k : 3 * k + 3] for k in range(n + 1)]
        U = [w[off + 2 * k : off + 2 * k + 2] for k in range(n)]
        D = w[off + 2 * n :]
        xn = rk4(ca.DM(X[n]), ca.DM(U[n - 1])).full().flatten().tolist()
        X = [list(x1)] + X[2:] + [xn]
        U = U[1:] + [U[-1]]
        D = (D[1:] + D[-1:]) if nd else []
        w_s = [v for x in X for v in x] + [v for u in U for v in u] + D

        per = (len(lam_g) - 3) // n
        blocks = [lam_g[3 + per * k : 3 + per * (k + 1)] for k in range(n)]
        # the x_0 constraint takes the multiplier of the first dynamics constraint
        lg = blocks[0][:3] + [a for b in blocks[1:] + blocks[-1:] for a in b]
        lxX = lam_x[3:off] + lam_x[off - 3 : off]
        lxU = lam_x[off + 2 : off + 2 * n] + lam_x[off + 2 * n - 2 : off + 2 * n]
        lxD = (lam_x[off + 2 * n + 1 :] + lam_x[-1:]) if nd else []
        return w_s, lxX + lxU + lxD, lg

    def step(self, x, u):
        """The state one period after `x` with the control `u` (the exact model: one RK4 step)."""
        if self.model is None:
            xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
            self.model = ca.Function("model", [xs, us], [rk4(xs, us)])
        return self.model(x, u).full().flatten().tolist()

    def closed_loop(self, inst, steps):
        """The MPC from `inst`'s x0 for `steps` periods: one record per period t = 0..steps
        (0: the cold solve), each with the first control that moves x_t to x_{t+1}."""
        x = list(inst["x0"])
        previous = None
        periods = []
        for t in range(steps + 1):
            previous = self.solve(inst, warm_from=previous, x0=x)
            periods.append({
                "name": inst["name"],
                "stage": self.stage,
                "t": t,
                "status": previous["status"],
                "success": previous["success"],
                "iterations": previous["iterations"],
                "solve_time_us": previous["solve_time_us"],
                "u0": previous["u"][0],
            })
            x = self.step(x, self.applied(previous["u"][0]))
        return periods

    def applied(self, u):
        """The control the robot applies: saturated to the input bounds, non-finite -> 0."""
        v_lb, v_ub = SPEED_BOUNDS[self.stage]
        out = []
        for value, lo, hi in zip(u, (v_lb, -1.0), (v_ub, 1.0)):
            out.append(min(max(value, lo), hi) if math.isfinite(value) else 0.0)
        return out

    def solve(self, inst, warm_from=None, repeat=1, x0=None):
        """Cold solve of `inst`, or with `warm_from` (a previous record) the warm-started step
        from `x0` (default: the instance's `warm_x0`); timed `repeat` times from the same start
        (median)."""
        n = self.n
        if x0 is None:
            x0 = inst["warm_x0"] if warm_from else inst["x0"]
        p = list(x0) + list(inst["goal"]) + [v for o in inst["obstacles"] for v in o] + list(inst["target"])
        if warm_from:
            solver = self.warm()
            w0, lx0, lg0 = self.shift(warm_from["w"], warm_from["lam_x"], warm_from["lam_g"], x0)
        else:
            solver = self.solver
            w0 = list(x0) * (n + 1) + [0.0] * (2 * n) + [0.0] * self.nd
            lx0, lg0 = 0.0, 0.0
        times = []
        for _ in range(max(repeat, 1)):
            start = time.perf_counter()
            sol = solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg,
                         lam_x0=lx0, lam_g0=lg0)
            times.append(time.perf_counter() - start)
        elapsed = statistics.median(times)
        stats = solver.stats()
        w = sol["x"].full().flatten().tolist()
        g = sol["g"].full().flatten().tolist()
        viol = 0.0
        for gi, lo, hi in zip(g, self.lbg, self.ubg):
            viol = max(viol, lo - gi, gi - hi)
        for wi, lo, hi in zip(w, self.lbw, self.ubw):
            viol = max(viol, lo - wi, wi - hi)
        x = [w[3 * k : 3 * k + 3] for k in range(n + 1)]
        off = 3 * (n + 1)
        u = [w[off + 2 * k : off + 2 * k + 2] for k in range(n)]
        delta = w[off + 2 * n :]
        return {
            "name": inst["name"],
            "stage": self.stage,
            "mode": "warm" if warm_from else "cold",
            "status": stats["return_status"],
            "success": bool(stats["success"]),
            "iterations": int(stats["iter_count"]),
            "objective": float(sol["f"]),
            "max_violation": max(viol, 0.0),
            "solve_time_us": elapsed * 1e6,
            "x": x,
            "u": u,
            "slack": delta,
            "w": w,
            "lam_x": sol["lam_x"].full().flatten().tolist(),
            "lam_g": sol["lam_g"].full().flatten().tolist(),
        }


def finite_or_null(value):
    """`value` with every non-finite float (a failed solve's objective or controls) as None,
    which the harness reads as `null`."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", required=True)
    ap.add_argument("--horizon", type=int, default=None, help="N (default: the file's N)")
    ap.add_argument("--json", default=None, help="write the records here")
    ap.add_argument("--limit", type=int, default=None, help="solve only the first K instances")
    ap.add_argument("--repeat", type=int, default=1, help="time each solve R times (median)")
    ap.add_argument("--warm", action="store_true", help="also the warm-started step (instances with warm_x0)")
    ap.add_argument("--closed-loop", type=int, default=0, metavar="S",
                    help="also run the MPC for S periods from every instance's x0")
    args = ap.parse_args()
    with open(args.instances) as fh:
        data = json.load(fh)
    n = args.horizon or data["N"]
    instances = data["instances"][: args.limit]
    problems = {}
    records = []
    for inst in instances:
        stage = inst["stage"]
        if stage not in problems:
            problems[stage] = Problem(stage, n)
        cold = problems[stage].solve(inst, repeat=args.repeat)
        records.append(cold)
        if args.warm and "warm_x0" in inst:
            records.append(problems[stage].solve(inst, warm_from=cold, repeat=args.repeat))
    for r in records:
        print(f"{r['name']:<14} {r['mode']:<4} {r['status']:<22} it {r['iterations']:>4}  obj {r['objective']:.10g}"
              f"  viol {r['max_violation']:.1e}  {r['solve_time_us'] / 1e3:8.2f} ms", file=sys.stderr)
    loop = []
    if args.closed_loop > 0:
        for inst in instances:
            loop.extend(problems[inst["stage"]].closed_loop(inst, args.closed_loop))
        for stage in sorted({p["stage"] for p in loop}):
            times = sorted(p["solve_time_us"] for p in loop if p["stage"] == stage and p["t"] > 0)
            print(f"closed loop {stage}: {len(times)} periods, median {statistics.median(times) / 1e3:.2f} ms",
                  file=sys.stderr)
    for r in records:
        del r["w"], r["lam_x"], r["lam_g"]
    out = finite_or_null({"solver": f"CasADi {ca.__version__} + IPOPT", "N": n, "records": records,
                          "loop": loop})
    # allow_nan=False: the output is strict JSON, never `NaN` or `Infinity`.
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, allow_nan=False)
    else:
        json.dump(out, sys.stdout, allow_nan=False)


if __name__ == "__main__":
    main()
