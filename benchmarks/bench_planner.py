"""One CEM planning cycle, four ways, on one thread: TorchRL's CEMPlanner, a plain rollout, ours fp32/bf16.

    OMP_NUM_THREADS=1 python benchmarks/bench_planner.py [--paper-iters 2] [--paper-candidates 200] [--compile]

(a) ``torchrl.modules.planners.CEMPlanner`` over an EnvBase whose state is the K-frame latent
window (one predictor call per step, reward = -MSE to the goal latent, the (5, 2) action block
flattened to 10); (b) CEM re-implemented with every window rebuilt and run through the full
predictor; (c) :class:`LatentCEMPlanner` fp32; (d) the same under bf16 autocast. All times are
from this run; ratios are to (a). The CPU's model, its capability and whether it computes bf16
natively (what the dtype defaults follow: ``sandwich_rl.hardware``), and its fp32 and bf16
matrix-product peaks head the output; each predictor call's rate is read against the peak of its own dtype, and against the rate its
own matrix products reach alone at the shapes a call gives them (small row counts: the square
peak is not what these shapes can reach). ``--compile``
adds eager against ``torch.compile`` for the rollout call, timed alternately.
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.modules.planners import CEMPlanner

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner
from sandwich_rl.hardware import describe

CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "medium_maze"


class LatentWindowEnv(EnvBase):
    """The world model as a TorchRL env: state = the last K latent frames and K-1 executed actions."""

    batch_locked = False

    def __init__(self, wm: JEPAWorldModel, goal_v: torch.Tensor):
        super().__init__(batch_size=torch.Size([]))
        cfg, k = wm.config, wm.config.history
        self.wm, self.goal_v = wm, goal_v
        self.observation_spec = Composite(
            win_v=Unbounded((k, cfg.visual_dim)), win_p=Unbounded((k, cfg.proprio_dim)),
            win_a=Unbounded((k - 1, cfg.action_dim)))
        self.action_spec = Bounded(-1.0, 1.0, (cfg.frameskip * cfg.action_in,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, td):
        return td.select("win_v", "win_p", "win_a").clone()

    def _step(self, td):
        cfg = self.wm.config
        z_a = self.wm.encode_action_raw(td["action"].unflatten(-1, (cfg.frameskip, cfg.action_in)))  # (N, Da)
        acts = torch.cat([td["win_a"], z_a.unsqueeze(-2)], -2)
        pv, pp = self.wm.predict(td["win_v"], td["win_p"], acts, last_only=True)
        reward = -(pv[:, -1] - self.goal_v).pow(2).mean(-1, keepdim=True)
        return TensorDict({
            "win_v": torch.cat([td["win_v"][:, 1:], pv[:, -1:]], 1), "win_p": torch.cat([td["win_p"][:, 1:], pp[:, -1:]], 1),
            "win_a": acts[:, 1:], "reward": reward, "done": torch.zeros_like(reward, dtype=torch.bool),
            "terminated": torch.zeros_like(reward, dtype=torch.bool)}, td.batch_size)

    def _set_seed(self, seed):
        return seed


def plain_cem(wm, z_v, z_p, past, goal_v, n=200, top_k=30, iters=10, horizon=5):
    """CEM whose rollout stacks each window and runs the whole predictor on it, step by step."""
    k = wm.config.history
    mean, std = torch.zeros(horizon, 5, 2), torch.ones(horizon, 5, 2)
    w = 2.0 ** torch.arange(horizon)
    w = w / w.sum()
    for _ in range(iters):
        cand = (mean + std * torch.randn(n, horizon, 5, 2)).clamp(-1, 1)
        za = torch.cat([wm.encode_action_raw(past).expand(n, -1, -1), wm.encode_action_raw(cand)], 1)
        vs, ps, az, preds = list(z_v.expand(n, -1, -1).unbind(1)), list(z_p.expand(n, -1, -1).unbind(1)), [], []
        az = list(za[:, : z_v.shape[1]].unbind(1))
        for h in range(horizon):
            v, p = wm.predict(torch.stack(vs[-k:], 1), torch.stack(ps[-k:], 1), torch.stack(az[-k:], 1))
            preds.append(v[:, -1])
            vs.append(v[:, -1]), ps.append(p[:, -1])
            if h + 1 < horizon:
                az.append(za[:, z_v.shape[1] + h])
        cost = ((torch.stack(preds, 1) - goal_v.unsqueeze(1)).pow(2).mean(-1) * w).sum(-1)
        elites = cand[cost.topk(top_k, largest=False).indices]
        mean, std = elites.mean(0), elites.std(0)
    return mean


def timed(fn, repeats=2):
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def inputs(wm):
    cfg = wm.config
    g = torch.Generator().manual_seed(0)
    return (torch.randn(1, cfg.history, cfg.visual_dim, generator=g), torch.randn(1, cfg.history, cfg.proprio_dim, generator=g),
            torch.rand(cfg.history - 1, 5, 2, generator=g) * 2 - 1, torch.randn(1, cfg.visual_dim, generator=g))


def ours(wm, dtype=None, n=200, iters=10, horizon=5):
    z_v, z_p, past, goal_v = inputs(wm)
    planner = LatentCEMPlanner(wm, num_candidates=n, top_k=30, optim_steps=iters, horizon=horizon, autocast_dtype=dtype)
    return lambda: planner.optimize(z_v, z_p, past, goal_v, None)


def predictor_flops(cfg, n, tokens):
    """Multiply-add FLOPs of one predictor call on ``tokens`` frames of ``n`` candidates, last-frame readout."""
    d, inner = cfg.token_dim, cfg.heads * cfg.head_dim
    rest = 2 * (inner * d + 2 * d * cfg.mlp_dim)  # attention output + MLP, per token
    qkv = 2 * d * 3 * inner
    return n * ((cfg.depth - 1) * tokens * (qkv + rest) + tokens * qkv + rest)


OP_GROUPS = {  # profiler op name -> what it is, for the time breakdown of a predictor call
    "matrix products": ("aten::addmm", "aten::mm", "aten::bmm"),
    "attention kernel": ("aten::_scaled_dot_product_flash_attention_for_cpu",),
    "layer norm, GELU, adds": ("aten::native_layer_norm", "aten::gelu", "aten::add"),
    "copies (layout changes)": ("aten::copy_", "aten::cat"),
}


def time_breakdown(fn) -> dict:
    """Share of ``fn``'s own CPU time per :data:`OP_GROUPS` entry (and ``other``), from torch.profiler."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    own = {e.key: e.self_cpu_time_total for e in prof.key_averages()}
    total = sum(own.values())
    shares = {group: sum(own.get(op, 0.0) for op in ops) / total for group, ops in OP_GROUPS.items()}
    shares["other"] = 1.0 - sum(shares.values())
    return shares


def matmul_peaks() -> dict:
    """GFLOP/s of one 2048^2 square product per dtype, on the current threads."""
    peaks = {}
    for dtype in (torch.float32, torch.bfloat16):
        a = torch.randn(2048, 2048).to(dtype)
        peaks[dtype] = 2 * 2048**3 / timed(lambda: a @ a, 3) / 1e9
    return peaks


def compile_section(wm, n=200, horizon=5, repeats=15):
    """Eager against ``torch.compile`` (fixed shapes) for the planner's rollout call, fp32 and bf16.

    The two are timed alternately in one run, so load on the machine falls on both alike; the
    compile time is the first call's.
    """
    cfg = wm.config
    g = torch.Generator().manual_seed(0)
    z_v, z_p = torch.randn(1, cfg.history, cfg.visual_dim, generator=g), torch.randn(1, cfg.history, cfg.proprio_dim, generator=g)
    z_a = torch.randn(n, cfg.history + horizon - 1, cfg.action_dim, generator=g)
    print(f"\n== torch.compile of the rollout ({n} candidates, a full {cfg.history}-frame context, horizon {horizon})")
    for dtype in (torch.float32, torch.bfloat16):
        compiled = torch.compile(wm.rollout, dynamic=False)

        def call(fn):
            ctx = torch.autocast("cpu", dtype) if dtype != torch.float32 else contextlib.nullcontext()
            with torch.inference_mode(), ctx:
                return fn(z_v, z_p, z_a, horizon)

        t0 = time.perf_counter()
        call(compiled)
        compile_s = time.perf_counter() - t0
        times = {"eager": [], "compiled": []}
        for _ in range(repeats):
            for name, fn in (("eager", wm.rollout), ("compiled", compiled)):
                t0 = time.perf_counter()
                call(fn)
                times[name].append(time.perf_counter() - t0)
        eager, comp = (statistics.median(times[k]) for k in ("eager", "compiled"))
        diff = float((call(wm.rollout)[0].float() - call(compiled)[0].float()).abs().max())
        print(f"  {str(dtype).split('.')[-1]:9s} eager {eager * 1e3:7.1f} ms   compiled {comp * 1e3:7.1f} ms   "
              f"x{eager / comp:.2f}   (compiling: {compile_s:.0f} s; max |difference| of the predicted latents {diff:.1e})")


def shape_rates(wm, n) -> dict:
    """GFLOP/s per dtype of the predictor's own matrix products, alone, at the shapes a planning
    call gives them (``n`` candidates x ``K`` frames x ``P`` tokens rows, each ``nn.Linear``'s
    width): the rate its matrix work could reach, against the 2048^2 square peak."""
    cfg = wm.config
    rows = n * cfg.history * cfg.num_patches
    layers = [m for m in wm.predictor.modules() if isinstance(m, torch.nn.Linear)]
    flops = sum(2 * rows * m.in_features * m.out_features for m in layers)
    rates = {}
    for dtype in (torch.float32, torch.bfloat16):
        pairs = [(torch.randn(rows, m.in_features).to(dtype), m.weight.detach().t().contiguous().to(dtype)) for m in layers]
        rates[dtype] = flops / timed(lambda: [a @ w for a, w in pairs], 3) / 1e9
    return rates


def section(name, wm, iters, n, peak):
    z_v, z_p, past, goal_v = inputs(wm)
    cfg = wm.config
    env = LatentWindowEnv(wm, goal_v)
    state = TensorDict(win_v=z_v[0], win_p=z_p[0], win_a=wm.encode_action_raw(past), batch_size=[])
    torchrl_cem = CEMPlanner(env, planning_horizon=5, optim_steps=iters, num_candidates=n, top_k=30)
    with torch.no_grad():
        rows = [("(a) torchrl CEMPlanner", timed(lambda: torchrl_cem.planning(state.clone()), 1)),
                ("(b) plain full-window", timed(lambda: plain_cem(wm, z_v, z_p, past, goal_v, n, 30, iters), 1)),
                ("(c) ours fp32", timed(ours(wm, None, n, iters))),
                ("(d) ours bf16", timed(ours(wm, torch.bfloat16, n, iters)))]
    print(f"\n== {name}: one CEM cycle, {n} candidates x {iters} iterations x horizon 5 "
          f"({'paper settings' if (n, iters) == (200, 10) else 'REDUCED from 200 x 10'})")
    base = rows[0][1]
    for label, t in rows:
        print(f"  {label:26s} {t * 1e3:9.1f} ms   x{base / t:6.1f} vs (a)")
    x = torch.randn(n, cfg.history, cfg.visual_dim), torch.randn(n, cfg.history, cfg.proprio_dim), torch.randn(n, cfg.history, cfg.action_dim)
    calls = lambda: [wm.predictor(*x, last_only=True) for _ in range(5)]  # noqa: E731
    with torch.inference_mode():
        t = timed(calls) / 5
    rate = predictor_flops(cfg, n, cfg.history) / t / 1e9
    print(f"  predictor, full {cfg.history}-frame window: {t * 1e3:.1f} ms/call, "
          f"{rate:.0f} GFLOP/s achieved ({100 * rate / peak[torch.float32]:.0f}% of the fp32 matmul peak)")
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16):
        t16 = timed(calls) / 5
    rate16 = predictor_flops(cfg, n, cfg.history) / t16 / 1e9
    print(f"  the same under bf16 autocast: {t16 * 1e3:.1f} ms/call, {rate16:.0f} GFLOP/s "
          f"({100 * rate16 / peak[torch.bfloat16]:.0f}% of the bf16 matmul peak)")
    for episodes in (1, 4):  # one episode's candidates per call, or four planned together (--batch-episodes 4)
        rates = shape_rates(wm, episodes * n)
        print(f"  its matrix products alone at their own shapes ({episodes} x {n} x {cfg.history} x {cfg.num_patches} "
              "rows): " + ", ".join(f"{str(d).split('.')[-1]} {r:.0f} GFLOP/s ({100 * r / peak[d]:.0f}% of the square "
                                    "peak)" for d, r in rates.items()))
    peak = peak[torch.float32]
    with torch.inference_mode():
        shares = time_breakdown(calls)
    print("  where a predictor call's time goes: " + ", ".join(f"{g} {100 * f:.0f}%" for g, f in shares.items()))
    print(f"  the matrix products alone run at ~{rate / shares['matrix products']:.0f} GFLOP/s "
          f"({100 * rate / shares['matrix products'] / peak:.0f}% of peak); with every other op free the call "
          f"would reach that")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--paper-iters", type=int, default=2, help="CEM iterations for paper-push (paper: 10)")
    parser.add_argument("--paper-candidates", type=int, default=200)
    parser.add_argument("--compile", action="store_true",
                        help="also time torch.compile of the rollout against eager (minutes of compiling)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    peaks = matmul_peaks()
    print(f"CPU: {describe('cpu')}; threads: {torch.get_num_threads()}; matmul peak (2048^2 square): "
          f"fp32 {peaks[torch.float32]:.0f}, bf16 {peaks[torch.bfloat16]:.0f} GFLOP/s "
          f"(bf16/fp32 {peaks[torch.bfloat16] / peaks[torch.float32]:.1f}x)")
    peak = peaks
    maze = JEPAWorldModel.from_checkpoint(CKPT) if CKPT.is_dir() else JEPAWorldModel("cpu-maze").eval()
    section(f"cpu-maze ({'checkpoint' if CKPT.is_dir() else 'random weights'})", maze, 10, 200, peak)
    section("paper-push (random weights)", JEPAWorldModel("paper-push").eval(), args.paper_iters, args.paper_candidates, peak)

    print("\n== how one cycle (ours, fp32 / bf16, 10 iterations) grows, cpu-maze unless named")
    print(f"  {'setting':28s} {'fp32 ms':>9s} {'bf16 ms':>9s}")
    settings = [(f"horizon {h}", maze, 200, h, 10) for h in (3, 5, 8)]
    settings += [(f"candidates {n}", maze, n, 5, 10) for n in (100, 200, 400)]
    settings += [("model tiny", JEPAWorldModel("tiny").eval(), 200, 5, 10), ("model cpu-maze", maze, 200, 5, 10),
                 (f"model paper ({args.paper_iters} iterations)", JEPAWorldModel("paper-push").eval(), 200, 5, args.paper_iters)]
    for label, wm, n, h, iters in settings:
        fp32 = timed(ours(wm, None, n, iters, h), 1)
        bf16 = timed(ours(wm, torch.bfloat16, n, iters, h), 1)
        print(f"  {label:28s} {fp32 * 1e3:9.1f} {bf16 * 1e3:9.1f}")
    if args.compile:
        compile_section(maze)


if __name__ == "__main__":
    main()
