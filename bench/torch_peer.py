#!/usr/bin/env python3
"""PyTorch peer benchmark: the iDP3 diffusion policy network (pyramid point encoder, state MLP,
FiLM-conditioned 1D U-Net) on the same shapes as the Rust/burn implementation, timing one training
step and one full DDIM inference call on the CPU (or, with ``--device cuda``, the GPU).

With ``"policy": "dp"`` in the config it is the image Diffusion Policy instead: a ResNet18 with
GroupNorm (channels/16 groups, no classifier, first-stage width ``resnet_width``) on random
``crop_size`` RGB crops, the raw state beside its features, epsilon prediction; the config is then
the Rust ``DpConfig`` (its integer fields ``crop_size`` and ``resnet_width`` replace the point
encoder's).

Usage:
    python3 bench/torch_peer.py --config CONFIG.json [--device cpu|cuda] [--threads 2]
        [--train-batch 32] [--train-iters 3] [--infer-iters 3] [--out RESULT.json]

The config (written by the Rust side; the contract)
---------------------------------------------------
::

    {"horizon": 16, "n_obs_steps": 2, "n_action_steps": 15, "action_dim": 25, "state_dim": 32,
     "num_points": 4096, "encoder_hidden": 128, "encoder_out": 128, "encoder_stages": 4,
     "state_hidden": 64, "state_out": 64, "down_dims": [256, 512, 1024], "kernel_size": 5,
     "n_groups": 8, "step_embed_dim": 128, "train_timesteps": 50, "inference_steps": 10,
     "ddim": "reference"}

All fields are integers except ``down_dims`` (a list of integers), ``ddim`` (``"reference"`` or
``"textbook"``; it only selects the DDIM update formula, which does not change the timing; optional,
default ``"reference"``) and ``encoder`` (``"conv_pyramid"``, iDP3's, the default; ``"conv"``;
``"linear"``, DP3's MLP with LayerNorm, widths 64/128/256; ``"linear_pyramid"``; the paper's
encoder ablation; ``encoder_hidden`` and ``encoder_stages`` apply to the first two only). ``n_action_steps`` is read but unused (the network always predicts the
whole horizon). Unknown extra fields are ignored. For these values the parameter counts are: point
encoder 263,808, state MLP 6,272, U-Net 68,527,257.

What it measures
----------------
* Training (``torch_train_s_per_batch``, ``torch_train_samples_per_s``): one step on a batch of
  ``--train-batch`` random samples: encode the ``n_obs_steps`` point-cloud/state frames, sample
  t ~ U{0..T-1} and noise, noise the actions with the squaredcos_cap_v2 schedule, predict x0 with
  the U-Net, MSE loss, backward, AdamW(lr 1e-4, betas (0.95, 0.999), wd 1e-6) step, zero_grad.
  One untimed warm-up step, then ``--train-iters`` timed steps; the reported figure is the MEDIAN
  step time (``torch_train_s_per_batch_best`` gives the fastest one too);
  samples/s = batch / median step time.
* Inference (``torch_infer_ms``): batch 1 under ``torch.no_grad()``: encode the observation frames,
  then the ``inference_steps``-step DDIM loop (timesteps ``(steps-1)*r, ..., r, 0`` with
  ``r = T // steps``, eta 0, x0 clipped to [-1, 1]). One untimed warm-up call, then
  ``--infer-iters`` timed calls; MEDIAN in milliseconds (``torch_infer_ms_best`` is the fastest).

``torch.set_num_threads(--threads)`` (default 2), ``torch.set_num_interop_threads(1)``, float32.
With ``--device cuda`` every tensor and the networks live on the GPU (``torch.set_default_device``),
each timed step or call ends with ``torch.cuda.synchronize()``, and TF32 stays off (burn's CUDA
backend computes in float32); without a usable GPU the result is ``"available": false``.

Output (one JSON line on stdout, also written to --out):
``{"available": true, "torch_version", "threads", "train_batch", "torch_train_samples_per_s",
"torch_train_s_per_batch", "torch_infer_ms", "params_point_encoder", "params_state_mlp",
"params_unet", ...}`` plus a few descriptive extras (``train_iters``, ``infer_iters``,
``train_statistic``/``infer_statistic`` = "median", ``..._best`` figures, ``num_points``).
If ``import torch`` fails: ``{"available": false, "reason": "..."}`` and exit 0.
A missing or malformed config: message naming the file on stderr and exit 2.

Python 3.11, torch + stdlib only.
"""
import argparse
import json
import math
import statistics
import sys
import time

REQUIRED_INT_FIELDS = (
    "horizon", "n_obs_steps", "n_action_steps", "action_dim", "state_dim", "num_points",
    "encoder_hidden", "encoder_out", "encoder_stages", "state_hidden", "state_out",
    "kernel_size", "n_groups", "step_embed_dim", "train_timesteps", "inference_steps",
)


# The paper's encoder ablation: iDP3's (Conv+Pyramid), Conv, DP3's MLP (Linear), Linear+Pyramid.
ENCODERS = ("conv_pyramid", "conv", "linear", "linear_pyramid")


class ConfigError(Exception):
    """A problem with the config file: reported on stderr, exit code 2."""


# The image Diffusion Policy's config (``"policy": "dp"``): a ResNet18 with GroupNorm on
# ``crop_size`` RGB crops instead of the point encoder and state MLP.
DP_INT_FIELDS = (
    "horizon", "n_obs_steps", "n_action_steps", "action_dim", "state_dim", "crop_size",
    "resnet_width", "kernel_size", "n_groups", "step_embed_dim", "train_timesteps",
    "inference_steps",
)


def load_config(path):
    try:
        with open(path, "r", encoding="utf-8") as f:
            cfg = json.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {path!r} not found")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file {path!r}: {e}")
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {path!r} is not valid JSON: {e}")
    if not isinstance(cfg, dict):
        raise ConfigError(f"config file {path!r}: top level must be a JSON object")
    out = {}
    policy = cfg.get("policy", "idp3")
    if policy not in ("idp3", "dp"):
        raise ConfigError(f"config file {path!r}: field 'policy' must be \"idp3\" or \"dp\" (got {policy!r})")
    out["policy"] = policy
    for k in (DP_INT_FIELDS if policy == "dp" else REQUIRED_INT_FIELDS):
        v = cfg.get(k)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"config file {path!r}: field {k!r} missing or not an integer (got {v!r})")
        if v <= 0 and k != "n_action_steps":
            raise ConfigError(f"config file {path!r}: field {k!r} must be positive (got {v})")
        out[k] = v
    dd = cfg.get("down_dims")
    if (not isinstance(dd, list) or not dd
            or any(isinstance(d, bool) or not isinstance(d, int) or d <= 0 for d in dd)):
        raise ConfigError(f"config file {path!r}: field 'down_dims' missing or not a non-empty list of positive integers (got {dd!r})")
    out["down_dims"] = list(dd)
    ddim = cfg.get("ddim", "reference")
    if ddim not in ("reference", "textbook"):
        raise ConfigError(f"config file {path!r}: field 'ddim' must be \"reference\" or \"textbook\" (got {ddim!r})")
    out["ddim"] = ddim
    encoder = cfg.get("encoder", "resnet18_gn" if policy == "dp" else "conv_pyramid")
    if policy == "dp":
        encoder = "resnet18_gn"
    elif encoder not in ENCODERS:
        raise ConfigError(f"config file {path!r}: field 'encoder' must be one of {', '.join(ENCODERS)} (got {encoder!r})")
    out["encoder"] = encoder
    # Shape checks that would otherwise fail deep inside torch.
    for d in out["down_dims"]:
        if d % out["n_groups"]:
            raise ConfigError(f"config file {path!r}: down_dims entry {d} not divisible by n_groups {out['n_groups']}")
    if out["step_embed_dim"] % 2 or out["step_embed_dim"] < 4:
        raise ConfigError(f"config file {path!r}: step_embed_dim must be even and >= 4")
    if out["kernel_size"] % 2 == 0:
        raise ConfigError(f"config file {path!r}: kernel_size must be odd (same-length convolution)")
    if out["inference_steps"] > out["train_timesteps"]:
        raise ConfigError(f"config file {path!r}: inference_steps > train_timesteps")
    n_down = len(out["down_dims"]) - 1
    if out["horizon"] % (2 ** n_down):
        raise ConfigError(f"config file {path!r}: horizon {out['horizon']} not divisible by 2^{n_down}")
    return out


def build_models(torch, cfg):
    nn = torch.nn
    F = torch.nn.functional

    class PyramidPointEncoder(nn.Module):
        """iDP3's encoder; with pyramid=False the "Conv" ablation (only the last stage projected)."""

        def __init__(self, hidden, out, stages, pyramid=True):
            super().__init__()
            self.pyramid = pyramid
            self.conv_in = nn.Conv1d(3, hidden, 1)
            self.layers = nn.ModuleList([nn.Conv1d(hidden, hidden, 1) for _ in range(stages)])
            self.global_layers = nn.ModuleList([nn.Conv1d(2 * hidden, hidden, 1) for _ in range(stages)])
            self.conv_out = nn.Conv1d((stages if pyramid else 1) * hidden, out, 1)

        def forward(self, pts):  # [B, N, 3] -> [B, out]
            y = F.relu(self.conv_in(pts.transpose(1, 2)))
            collected = []
            for layer, glayer in zip(self.layers, self.global_layers):
                y = F.relu(layer(y))
                g = y.amax(dim=2, keepdim=True).expand_as(y)
                y = F.relu(glayer(torch.cat([y, g], dim=1)))
                collected.append(y)
            x = self.conv_out(torch.cat(collected, dim=1) if self.pyramid else y)
            return x.amax(dim=2)

    class MlpPointEncoder(nn.Module):
        """DP3's encoder ("Linear"): per-point Linear -> LayerNorm -> ReLU (64, 128, 256), max-pool,
        Linear -> LayerNorm; with pyramid=True ("Linear+Pyramid") every layer's output is pooled."""

        def __init__(self, out, pyramid=False, dims=(64, 128, 256)):
            super().__init__()
            self.pyramid = pyramid
            widths = (3,) + tuple(dims)
            self.layers = nn.ModuleList([nn.Linear(a, b) for a, b in zip(widths, widths[1:])])
            self.norms = nn.ModuleList([nn.LayerNorm(b) for b in dims])
            self.projection = nn.Linear(sum(dims) if pyramid else dims[-1], out)
            self.projection_norm = nn.LayerNorm(out)

        def forward(self, pts):  # [B, N, 3] -> [B, out]
            y, kept = pts, []
            for layer, norm in zip(self.layers, self.norms):
                y = F.relu(norm(layer(y)))
                kept.append(y)
            y = torch.cat(kept, dim=2) if self.pyramid else y
            return self.projection_norm(self.projection(y.amax(dim=1)))

    class BasicBlock(nn.Module):
        def __init__(self, cin, cout, stride):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.GroupNorm(max(cout // 16, 1), cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.GroupNorm(max(cout // 16, 1), cout)
            self.downsample = None
            if stride != 1 or cin != cout:
                self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                                nn.GroupNorm(max(cout // 16, 1), cout))

        def forward(self, x):
            h = F.relu(self.bn1(self.conv1(x)))
            h = self.bn2(self.conv2(h))
            return F.relu(h + (x if self.downsample is None else self.downsample(x)))

    class ResNetGn(nn.Module):
        """DP's image encoder: torchvision's ResNet18 topology, every BatchNorm a GroupNorm of
        channels/16 groups, no classifier; [n, 3, h, w] -> [n, 8 * width]."""

        def __init__(self, width):
            super().__init__()
            self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
            self.bn1 = nn.GroupNorm(max(width // 16, 1), width)
            blocks, cin = [], width
            for stage in range(4):
                cout = width << stage
                blocks += [BasicBlock(cin, cout, 1 if stage == 0 else 2), BasicBlock(cout, cout, 1)]
                cin = cout
            self.blocks = nn.Sequential(*blocks)

        def forward(self, x):
            x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
            return self.blocks(x).mean(dim=(2, 3))

    class StateMlp(nn.Module):
        def __init__(self, inp, hidden, out):
            super().__init__()
            self.fc1 = nn.Linear(inp, hidden)
            self.fc2 = nn.Linear(hidden, out)

        def forward(self, x):
            return self.fc2(F.relu(self.fc1(x)))

    class Conv1dBlock(nn.Module):
        def __init__(self, cin, cout, k, groups):
            super().__init__()
            self.conv = nn.Conv1d(cin, cout, k, padding=k // 2)
            self.norm = nn.GroupNorm(groups, cout)

        def forward(self, x):
            return F.mish(self.norm(self.conv(x)))

    class ConditionalResidualBlock1D(nn.Module):
        def __init__(self, cin, cout, cond_dim, k, groups):
            super().__init__()
            self.block0 = Conv1dBlock(cin, cout, k, groups)
            self.block1 = Conv1dBlock(cout, cout, k, groups)
            self.cond_encoder = nn.Linear(cond_dim, 2 * cout)
            self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else None
            self.cout = cout

        def forward(self, x, cond):
            h = self.block0(x)
            e = self.cond_encoder(F.mish(cond)).reshape(cond.shape[0], 2, self.cout, 1)
            h = e[:, 0] * h + e[:, 1]
            h = self.block1(h)
            return h + (self.residual(x) if self.residual is not None else x)

    class SinusoidalPosEmb(nn.Module):
        def __init__(self, dim):
            super().__init__()
            half = dim // 2
            f = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / (half - 1)))
            self.register_buffer("freqs", f, persistent=False)

        def forward(self, t):  # [B] -> [B, dim]
            a = t.float()[:, None] * self.freqs[None, :]
            return torch.cat([a.sin(), a.cos()], dim=-1)

    class ConditionalUnet1D(nn.Module):
        def __init__(self, action_dim, global_cond_dim, step_dim, down_dims, k, groups):
            super().__init__()
            self.step_encoder = nn.Sequential(
                SinusoidalPosEmb(step_dim),
                nn.Linear(step_dim, 4 * step_dim),
                nn.Mish(),
                nn.Linear(4 * step_dim, step_dim),
            )
            cond_dim = step_dim + global_cond_dim
            dims = [action_dim] + list(down_dims)
            in_out = list(zip(dims[:-1], dims[1:]))
            self.down = nn.ModuleList()
            for i, (din, dout) in enumerate(in_out):
                last = i == len(in_out) - 1
                self.down.append(nn.ModuleList([
                    ConditionalResidualBlock1D(din, dout, cond_dim, k, groups),
                    ConditionalResidualBlock1D(dout, dout, cond_dim, k, groups),
                    nn.Conv1d(dout, dout, 3, stride=2, padding=1) if not last else nn.Identity(),
                ]))
            mid = dims[-1]
            self.mid = nn.ModuleList([
                ConditionalResidualBlock1D(mid, mid, cond_dim, k, groups),
                ConditionalResidualBlock1D(mid, mid, cond_dim, k, groups),
            ])
            self.up = nn.ModuleList()
            for din, dout in reversed(in_out[1:]):
                self.up.append(nn.ModuleList([
                    ConditionalResidualBlock1D(2 * dout, din, cond_dim, k, groups),
                    ConditionalResidualBlock1D(din, din, cond_dim, k, groups),
                    nn.ConvTranspose1d(din, din, 4, stride=2, padding=1),
                ]))
            self.final_block = Conv1dBlock(down_dims[0], down_dims[0], k, groups)
            self.final_conv = nn.Conv1d(down_dims[0], action_dim, 1)

        def forward(self, sample, t, global_cond):  # sample [B, H, A], t [B], global_cond [B, G]
            x = sample.transpose(1, 2)
            cond = torch.cat([self.step_encoder(t), global_cond], dim=-1)
            skips = []
            for res0, res1, downsample in self.down:
                x = res1(res0(x, cond), cond)
                skips.append(x)
                x = downsample(x)
            for res in self.mid:
                x = res(x, cond)
            for res0, res1, upsample in self.up:
                x = torch.cat([x, skips.pop()], dim=1)
                x = res1(res0(x, cond), cond)
                x = upsample(x)
            x = self.final_conv(self.final_block(x))
            return x.transpose(1, 2)

    kind = cfg["encoder"]
    if cfg["policy"] == "dp":
        # DP conditions on the image features and the raw (normalised) state.
        enc = ResNetGn(cfg["resnet_width"])
        smlp = nn.Identity()
        global_dim = cfg["n_obs_steps"] * (8 * cfg["resnet_width"] + cfg["state_dim"])
        unet = ConditionalUnet1D(cfg["action_dim"], global_dim, cfg["step_embed_dim"],
                                 cfg["down_dims"], cfg["kernel_size"], cfg["n_groups"])
        return enc, smlp, unet
    if kind in ("conv_pyramid", "conv"):
        enc = PyramidPointEncoder(cfg["encoder_hidden"], cfg["encoder_out"], cfg["encoder_stages"],
                                  pyramid=kind == "conv_pyramid")
    else:
        enc = MlpPointEncoder(cfg["encoder_out"], pyramid=kind == "linear_pyramid")
    smlp = StateMlp(cfg["state_dim"], cfg["state_hidden"], cfg["state_out"])
    global_dim = cfg["n_obs_steps"] * (cfg["encoder_out"] + cfg["state_out"])
    unet = ConditionalUnet1D(cfg["action_dim"], global_dim, cfg["step_embed_dim"], cfg["down_dims"],
                             cfg["kernel_size"], cfg["n_groups"])
    return enc, smlp, unet


def alphas_cumprod(torch, T):
    """squaredcos_cap_v2 (betas computed in float64, cast to float32, cumprod in float32)."""
    def abar(s):
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1.0 - abar((i + 1) / T) / abar(i / T), 0.999) for i in range(T)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float32), dim=0)


def count(module):
    return sum(p.numel() for p in module.parameters())


def run(torch, cfg, args):
    torch.manual_seed(0)
    enc, smlp, unet = build_models(torch, cfg)
    params = (count(enc), count(smlp), count(unet))
    acp = alphas_cumprod(torch, cfg["train_timesteps"])
    n_obs, H, A = cfg["n_obs_steps"], cfg["horizon"], cfg["action_dim"]
    S, T = cfg["state_dim"], cfg["train_timesteps"]
    image_policy = cfg["policy"] == "dp"
    # One observation frame: a point cloud [N, 3], or DP's RGB crop [3, crop, crop].
    frame = (3, cfg["crop_size"], cfg["crop_size"]) if image_policy else (cfg["num_points"], 3)

    def encode(obs, state):  # obs [B, n_obs, *frame], state [B, n_obs, S] -> [B, global_cond]
        B = obs.shape[0]
        pf = enc(obs.reshape(B * n_obs, *frame))
        sf = smlp(state.reshape(B * n_obs, S))
        return torch.cat([pf, sf], dim=-1).reshape(B, -1)

    # ---------------------------------------------------------------- training
    all_params = list(enc.parameters()) + list(smlp.parameters()) + list(unet.parameters())
    opt = torch.optim.AdamW(all_params, lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    Bt = args.train_batch
    enc.train(); smlp.train(); unet.train()

    def sync():
        if args.device == "cuda":
            torch.cuda.synchronize()

    def train_step():
        points = torch.randn(Bt, n_obs, *frame)
        state = torch.randn(Bt, n_obs, S)
        x0 = torch.randn(Bt, H, A)
        cond = encode(points, state)
        t = torch.randint(0, T, (Bt,))
        noise = torch.randn_like(x0)
        a = acp[t].reshape(Bt, 1, 1)
        x_t = a.sqrt() * x0 + (1.0 - a).sqrt() * noise
        pred = unet(x_t, t, cond)
        # iDP3 and DP3 predict the clean sample, DP the noise (the same cost).
        loss = torch.nn.functional.mse_loss(pred, noise if image_policy else x0)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        value = float(loss.detach())
        sync()
        return value

    train_step()  # warm-up, untimed
    train_times = []
    loss = float("nan")
    for _ in range(args.train_iters):
        t0 = time.perf_counter()
        loss = train_step()
        train_times.append(time.perf_counter() - t0)

    # ---------------------------------------------------------------- inference
    enc.eval(); smlp.eval(); unet.eval()
    steps = cfg["inference_steps"]
    ratio = T // steps
    timesteps = [i * ratio for i in reversed(range(steps))]
    textbook = cfg["ddim"] == "textbook"
    points1 = torch.randn(1, n_obs, *frame)
    state1 = torch.randn(1, n_obs, S)

    def infer():
        with torch.no_grad():
            cond = encode(points1, state1)
            x = torch.randn(1, H, A)
            for j, ts in enumerate(timesteps):
                x0 = unet(x, torch.tensor([ts]), cond)
                a_t = float(acp[ts])
                a_prev = float(acp[timesteps[j + 1]]) if j + 1 < len(timesteps) else 1.0
                if image_policy:
                    # Epsilon prediction: x0 from the noise estimate, then the DDIM step.
                    eps = x0
                    x0c = ((x - math.sqrt(1.0 - a_t) * eps) / math.sqrt(a_t)).clamp(-1.0, 1.0)
                    x = math.sqrt(a_prev) * x0c + math.sqrt(1.0 - a_prev) * eps
                    continue
                x0c = x0.clamp(-1.0, 1.0)
                if textbook:
                    eps = (x - math.sqrt(a_t) * x0c) / math.sqrt(1.0 - a_t)
                else:
                    # diffusers 0.11.1 DDIM with a sample-predicting model: the output is used as eps.
                    eps = x0
                x = math.sqrt(a_prev) * x0c + math.sqrt(1.0 - a_prev) * eps
            sync()
            return x

    infer()  # warm-up, untimed
    infer_times = []
    for _ in range(args.infer_iters):
        t0 = time.perf_counter()
        infer()
        infer_times.append(time.perf_counter() - t0)

    s_med = statistics.median(train_times) if train_times else float("nan")
    s_best = min(train_times) if train_times else float("nan")
    i_med = statistics.median(infer_times) if infer_times else float("nan")
    i_best = min(infer_times) if infer_times else float("nan")
    return {
        "available": True,
        "torch_version": torch.__version__,
        "device": args.device,
        "device_name": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "train_batch": Bt,
        "torch_train_samples_per_s": Bt / s_med,
        "torch_train_s_per_batch": s_med,
        "torch_infer_ms": i_med * 1e3,
        "policy": cfg["policy"],
        "params_encoder": params[0],
        "params_point_encoder": params[0],
        "params_state_mlp": params[1],
        "params_unet": params[2],
        "train_statistic": "median",
        "infer_statistic": "median",
        "train_iters": args.train_iters,
        "infer_iters": args.infer_iters,
        "torch_train_s_per_batch_best": s_best,
        "torch_train_samples_per_s_best": Bt / s_best,
        "torch_infer_ms_best": i_best * 1e3,
        "train_loss_last": loss,
        "num_points": cfg.get("num_points"),
        "inference_steps": steps,
        "ddim": cfg["ddim"],
        "encoder": cfg["encoder"],
    }


def finite_or_null(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: finite_or_null(v) for k, v in obj.items()}
    return obj


def emit(result, out_path):
    line = json.dumps(finite_or_null(result))
    print(line, flush=True)
    if out_path:
        with open(out_path, "w", encoding="utf-8") as f:
            f.write(line + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="network/shape config JSON written by the Rust side")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the network runs (default cpu)")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (default 2)")
    ap.add_argument("--train-batch", type=int, default=32, help="training batch size (default 32)")
    ap.add_argument("--train-iters", type=int, default=3, help="timed training steps (default 3)")
    ap.add_argument("--infer-iters", type=int, default=3, help="timed inference calls (default 3)")
    ap.add_argument("--out", help="also write the result JSON here")
    args = ap.parse_args(argv)
    for name in ("threads", "train_batch", "train_iters", "infer_iters"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")

    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"torch_peer: error: {e}", file=sys.stderr)
        return 2

    try:
        import torch
    except Exception as e:  # ImportError, or a broken install raising something else
        emit({"available": False, "reason": f"import torch failed: {type(e).__name__}: {e}"}, args.out)
        return 0

    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set (only possible before any parallel work starts)
    torch.set_default_dtype(torch.float32)
    if args.device == "cuda":
        if not torch.cuda.is_available():
            emit({"available": False, "reason": "torch sees no CUDA device"}, args.out)
            return 0
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        torch.set_default_device("cuda")
    emit(run(torch, cfg, args), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
