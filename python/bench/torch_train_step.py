"""PyTorch-eager reference for the trainer's step time: the same Decision Transformer with a GMM
head and the same AdamW step as the tch trainer, on random data generated once (the data
pipeline is not timed). Run it with the bench venv of scripts/setup_bench_torch.sh:

    py=$(scripts/setup_bench_torch.sh)
    "$py" python/bench/torch_train_step.py --preset small --context 3 20 --threads 2

One timed step = zero_grad(set_to_none=True), forward, loss, backward, clip_grad_norm_(5.0),
optimizer.step(). Prints a table, or one JSON object per config with --json.
"""

import argparse
import json
import math
import os
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {
    "tiny": dict(d=32, ff=64, layers=1, heads=2),
    "small": dict(d=200, ff=800, layers=3, heads=8),
    "large": dict(d=512, ff=2048, layers=4, heads=8),
}
N_MODES = 5
DROPOUT = 0.05
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
PAD_NEG = -1e9  # added to padded keys' scores; finite so a fully padded row stays finite
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class Attention(nn.Module):
    def __init__(self, d, heads, sdpa):
        super().__init__()
        assert d % heads == 0, "d must be a multiple of the head count"
        self.heads, self.hd, self.sdpa = heads, d // heads, sdpa
        self.qkv = nn.Linear(d, 3 * d)
        self.qkv_drop = nn.Dropout(DROPOUT)
        self.out = nn.Linear(d, d)

    def forward(self, x, bias):
        b, k, d = x.shape
        qkv = self.qkv_drop(self.qkv(x))
        q, kk, v = (t.view(b, k, self.heads, self.hd).transpose(1, 2) for t in qkv.split(d, -1))
        if self.sdpa:
            y = F.scaled_dot_product_attention(q, kk, v, attn_mask=bias, dropout_p=0.0)
        else:
            scores = (q @ kk.transpose(-2, -1)) * (1.0 / math.sqrt(self.hd)) + bias
            # Attention dropout is 0.0, i.e. the identity: not applied.
            y = scores.softmax(-1) @ v
        return self.out(y.transpose(1, 2).reshape(b, k, d))


class Block(nn.Module):
    def __init__(self, d, ff, heads, sdpa):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = Attention(d, heads, sdpa)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.GELU(), nn.Linear(ff, d), nn.Dropout(DROPOUT))

    def forward(self, x, bias):
        x = x + self.attn(self.ln1(x), bias)
        return x + self.ff(self.ln2(x))


class DecisionTransformer(nn.Module):
    """Tokens are obs ‖ previous action ‖ return-to-go, one per step of a K-step window."""

    def __init__(self, obs_dim, act_dim, context, d, ff, layers, heads, sdpa=False):
        super().__init__()
        tok = obs_dim + act_dim + 1
        self.act_dim = act_dim
        # Fixed normalisation buffers; mean 0 / std 1 here, but the sub and div are still paid.
        self.register_buffer("mean", torch.zeros(tok))
        self.register_buffer("std", torch.ones(tok))
        self.embed = nn.Sequential(nn.Linear(tok, d), nn.GELU(), nn.Linear(d, d))
        self.pos = nn.Embedding(context, d)
        self.drop = nn.Dropout(DROPOUT)
        self.blocks = nn.ModuleList(Block(d, ff, heads, sdpa) for _ in range(layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, N_MODES * (2 * act_dim + 1))
        # Future positions never contribute; built once, the padding part per batch.
        causal = torch.ones(context, context, dtype=torch.bool).tril()
        self.register_buffer("causal_bias", torch.zeros(context, context).masked_fill(~causal, float("-inf")))

    def forward(self, tokens, pad):
        b, k, _ = tokens.shape
        x = (tokens - self.mean) / self.std
        h = self.embed(x) + self.pos(torch.arange(k, device=tokens.device))
        h = self.drop(h)
        # [B, 1, K, K] float mask shared by all layers (and by both attention paths).
        bias = self.causal_bias[:k, :k] + (pad.to(h.dtype) * PAD_NEG)[:, None, None, :]
        for blk in self.blocks:
            h = blk(h, bias)
        out = self.head(self.ln_f(h))
        m, a = N_MODES, self.act_dim
        means = out[..., : m * a].reshape(b, k, m, a)
        raw_log_std = out[..., m * a : 2 * m * a].reshape(b, k, m, a)
        logits = out[..., 2 * m * a :]
        # Smoothly bounded to [LOG_STD_MIN, LOG_STD_MAX].
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw_log_std) + 1)
        return means, log_std, logits


def gmm_tanh_nll(means, log_std, logits, target, pad):
    """Mean over non-padded positions of -log p(a) for a tanh-squashed Gaussian mixture."""
    a = target.clamp(-0.999, 0.999)
    u = torch.atanh(a)[:, :, None, :]  # [B, K, 1, A]
    z = (u - means) * torch.exp(-log_std)
    log_n = (-0.5 * z * z - log_std - LOG_SQRT_2PI).sum(-1)  # [B, K, M]
    log_pu = torch.logsumexp(F.log_softmax(logits, -1) + log_n, -1)  # [B, K]
    log_pa = log_pu - torch.log1p(-a * a).sum(-1)
    valid = (~pad).to(log_pa.dtype)
    return -(log_pa * valid).sum() / valid.sum()


def random_batch(batch, context, obs_dim, act_dim, gen):
    tokens = torch.randn(batch, context, obs_dim + act_dim + 1, generator=gen)
    target = torch.rand(batch, context, act_dim, generator=gen) * 2 - 1
    # Right padding, ~10% of positions, never a whole window: pad length ~ Binomial(K-1, p).
    if context > 1:
        p = min(1.0, 0.1 * context / (context - 1))
        n_pad = torch.binomial(torch.full((batch,), float(context - 1)), torch.full((batch,), p), generator=gen)
    else:
        n_pad = torch.zeros(batch)
    pad = torch.arange(context)[None, :] >= (context - n_pad)[:, None]
    tokens[pad] = 0.0
    return tokens, target, pad


def make_optimizer(model, impl):
    """AdamW with decay on Linear weights only; impl: default, foreach, forloop or fused."""
    decay = [m.weight for m in model.modules() if isinstance(m, nn.Linear)]
    ids = {id(p) for p in decay}
    rest = [p for p in model.parameters() if id(p) not in ids]
    groups = [dict(params=decay, weight_decay=1e-4), dict(params=rest, weight_decay=0.0)]
    kw = dict(lr=5e-4, betas=(0.9, 0.999), eps=1e-8)
    if impl == "foreach":
        kw["foreach"] = True
    elif impl == "forloop":
        kw["foreach"] = False
    elif impl == "fused":
        kw["fused"] = True
    opt = torch.optim.AdamW(groups, **kw)
    return opt, resolved_impl(opt, decay + rest)


def resolved_impl(opt, params):
    """Which AdamW code path step() takes (the default depends on the device: no foreach on CPU)."""
    g = opt.param_groups[0]
    if g.get("fused"):
        return "fused"
    if g.get("foreach") is None:
        from torch.optim.optimizer import _default_to_fused_or_foreach

        _, foreach = _default_to_fused_or_foreach(params, differentiable=False, use_fused=False)
        return "foreach (default)" if foreach else "forloop (default)"
    return "foreach" if g["foreach"] else "forloop"


def build(args, preset, context):
    torch.manual_seed(0)
    cfg = PRESETS[preset]
    model = DecisionTransformer(args.obs_dim, args.action_dim, context, cfg["d"], cfg["ff"],
                                cfg["layers"], cfg["heads"], sdpa=args.sdpa)
    model.train()
    opt, impl = make_optimizer(model, args.adamw)
    gen = torch.Generator().manual_seed(0)
    data = random_batch(args.batch, context, args.obs_dim, args.action_dim, gen)
    return model, opt, impl, data


def train_step(model, opt, params, data):
    tokens, target, pad = data
    opt.zero_grad(set_to_none=True)
    loss = gmm_tanh_nll(*model(tokens, pad), target, pad)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 5.0)
    opt.step()
    return loss


def run_config(args, preset, context, threads):
    torch.set_num_threads(threads)
    model, opt, impl, data = build(args, preset, context)
    params = list(model.parameters())
    load = os.getloadavg()[0]
    for _ in range(args.warmup):
        train_step(model, opt, params, data)
    times = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        loss = train_step(model, opt, params, data)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return dict(
        framework="pytorch-eager",
        torch_version=torch.__version__,
        preset=preset,
        context=context,
        batch=args.batch,
        threads=threads,
        s_per_step=med,
        samples_per_s=args.batch / med,
        steps=args.steps,
        warmup=args.warmup,
        s_per_step_min=min(times),
        s_per_step_max=max(times),
        attention="sdpa" if args.sdpa else "manual",
        adamw=impl,
        params=sum(p.numel() for p in params),
        final_loss=float(loss.detach()),
        loadavg_1m_before=round(load, 2),
    )


def check_paths(args):
    """The manual and SDPA attention give the same loss (eval mode, so no dropout)."""
    out = []
    for sdpa in (False, True):
        args.sdpa = sdpa
        model, _, _, (tokens, target, pad) = build(args, args.preset[0], args.context[0])
        model.eval()
        with torch.no_grad():
            out.append(float(gmm_tanh_nll(*model(tokens, pad), target, pad)))
    ok = math.isfinite(out[0]) and abs(out[0] - out[1]) <= 1e-4 * max(1.0, abs(out[0]))
    print(f"loss manual={out[0]:.6f} sdpa={out[1]:.6f} {'ok' if ok else 'MISMATCH'}")
    return 0 if ok else 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", nargs="+", action="extend", choices=sorted(PRESETS))
    ap.add_argument("--context", nargs="+", action="extend", type=int, help="K (default: 3 20)")
    ap.add_argument("--threads", nargs="+", action="extend", type=int, help="default: 2")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=10, help="timed steps (median reported)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps before timing")
    ap.add_argument("--obs-dim", type=int, default=19, help="Lift's low-dim obs is 19")
    ap.add_argument("--action-dim", type=int, default=7)
    ap.add_argument("--sdpa", action="store_true", help="F.scaled_dot_product_attention with a float mask")
    ap.add_argument("--adamw", choices=["default", "foreach", "forloop", "fused"], default="default")
    ap.add_argument("--json", action="store_true", help="one JSON object per config, nothing else")
    ap.add_argument("--check", action="store_true", help="compare manual and SDPA attention, then exit")
    args = ap.parse_args(argv)
    args.preset = args.preset or ["small"]
    args.context = args.context or [3, 20]
    args.threads = args.threads or [2]
    if args.check:
        return check_paths(args)

    header = f"{'preset':<6} {'K':>3} {'batch':>5} {'thr':>3} {'attn':<6} {'s/step':>8} {'min':>8} {'samples/s':>10} {'steps':>5}  adamw"
    if not args.json:
        print(f"torch {torch.__version__}, eager, CPU; median of timed steps")
        print(header)
    for preset in args.preset:
        for context in args.context:
            for threads in args.threads:
                r = run_config(args, preset, context, threads)
                if args.json:
                    print(json.dumps(r), flush=True)
                else:
                    print(f"{preset:<6} {context:>3} {r['batch']:>5} {threads:>3} {r['attention']:<6} "
                          f"{r['s_per_step']:>8.4f} {r['s_per_step_min']:>8.4f} {r['samples_per_s']:>10.1f} "
                          f"{r['steps']:>5}  {r['adamw']}  (load {r['loadavg_1m_before']})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
