"""Fidelity of imagined futures on held-out clips: DiffDreamer vs the one-step autoregressive baseline.

    python -m i2d_world_model.evaluate_fidelity --checkpoint WM.pt --baseline AR.pt \\
        --bags held_out/ --out docs/img/world_model/
    python -m i2d_world_model.evaluate_fidelity --checkpoint WM.pt --baseline AR.pt --clips clips.npz --out OUT

Data: `--bags` (a folder of rosbags, read with `dataset.BagClipDataset` at the model's P, H and
frame size; `--trajectory driven`, the default, conditions each clip on the path the ego actually
drove over the horizon, what its recorded future frames show; `plan` on the plan of its step t) or
`--clips` (an .npz with frames (N, P+1+H, h, w, 3) uint8, trajectory (N, H, 2), rewards (N, H)).
Either model is optional (at least one).

Per model and horizon step k = 1..H (imagined from the recorded context with the recorded
trajectory, seeded):
- PSNR (dB, data range 255, per image then averaged; identical images give inf) and SSIM
  (Gaussian window 11, sigma 1.5, K1 = 0.01, K2 = 0.03, per RGB channel, 'valid' filtering;
  written here, no scikit-image), against the recorded future frame;
- reward-prediction error |r_hat_k - r_k| (mean) against the recorded rewards;
- the same PSNR / SSIM for `copy_last`, the last context frame repeated: the no-model reference a
  world model has to beat, and for `plan_warp`, the current frame warped to the trajectory's camera
  poses (plan_warp.PlanWarp, the current frame where the warp has no source): geometry, no learning.
Controllability: the same context imagined with a constant-left and a constant-right trajectory
(every step one Delta Y bin off straight, +-1/11 m per metre: a 5.2 degree path, 0.8 m sideways
over the horizon) must give futures whose image content moves the right way: driving left moves
the scene RIGHT in the image. `horizontal_shift` finds the horizontal displacement (pixels) of the
left future relative to the right one by normalised cross-correlation over integer shifts up to
half the width, on the band of rows just below the horizon (`probe_rows`: far road and its
markings, where the heading dominates the shift); positive = the left future's content lies to
the right = correct. Reported per step: mean shift and the fraction of clips with the correct
sign (and with the wrong one; shift 0 counts as neither). Why this probe: with the extreme bin
(+-0.45 m per metre) and the lower image half, which an earlier version used, left and right
futures drift apart by more than the search range and the periodic lane markings alias, so even
the exact geometric warp scored 46-66 % correct from k = 4 on (study_plan_warp.py); with this one it scores 100 % at
every step (data/heldout_explore, 24 clips).
Termination head (`termination_head.py`; with `--bags` and a checkpoint that has one, or
`--termination-only`): over EVERY clip of the held-out bags (stride 1, with the clips that end an
episode and those that start one, dataset.py `episode_ends` / `pad_start`), the head's probability
for the clip's last step k = H, on the RECORDED frames, against whether the episode terminated
there: each recorded policy step from the H-th of its episode on is judged once, each terminated
episode's last step is a positive. Precision, recall, specificity and balanced accuracy at
`--threshold` (0.5) on the head's sigmoid as trained (balanced by its BCE pos_weight w), and the
false terminations per 100 policy steps (what would cut imagined episodes short); the same under
'calibrated' for the probability at the data's class frequencies (odds / w,
`termination_head.calibrated_probability`) at the same threshold. Written to `termination_<model>.json` (with the missed and false-alarm steps)
and stdout.
No feature-space distance is computed (FID/FVD need hub weights; NOTES.md section 6).

Outputs in --out: `fidelity.csv` (model, step, psnr_db, ssim, reward_abs_err, n_clips), `fidelity.png`,
`controllability.csv` (model, step, mean_shift_px, frac_correct, frac_wrong, n_clips),
`case_<i>.png` (rows: context | ground truth; DiffDreamer and baseline with the recorded
trajectory; DiffDreamer left and right; the plan warp), and the table on stdout.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from i2d_common.graceful_stop import entry_point

PROBE_DY = 1.0 / 11.0   # centre of the Delta Y bin next to straight of the paper's 11 bins over (-0.5, 0.5) m
"""Delta Y per step of the controllability trajectories (metres, + = left)."""


# ================================================================================== metrics
def psnr(a: np.ndarray, b: np.ndarray, data_range: float = 255.0) -> float:
    """PSNR in dB of two same-shape images (uint8 or float in [0, data_range]); inf if identical."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f'psnr: shapes differ {a64.shape} vs {b64.shape}')
    mse = float(np.mean((a64 - b64) ** 2))
    return math.inf if mse == 0.0 else 10.0 * math.log10(data_range ** 2 / mse)


def _gaussian_window(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x ** 2) / (2 * sigma ** 2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = 255.0, win_size: int = 11, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> float:
    """Mean SSIM (Wang et al. 2004) of two (h, w) or (h, w, C) images, per channel then averaged.

    Gaussian window `win_size` x `win_size` (shrunk to the largest odd size that fits a smaller
    image), 'valid' filtering, C1 = (k1 L)^2, C2 = (k2 L)^2, unbiased-free (population) moments."""
    a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a64.shape != b64.shape:
        raise ValueError(f'ssim: shapes differ {a64.shape} vs {b64.shape}')
    if a64.ndim == 2:
        a64, b64 = a64[..., None], b64[..., None]
    h, w, c = a64.shape
    size = min(win_size, h, w)
    size -= (size + 1) % 2  # odd
    win = _gaussian_window(size, sigma)[None, None].repeat(c, 1, 1, 1)
    x = torch.from_numpy(a64).permute(2, 0, 1)[None]
    y = torch.from_numpy(b64).permute(2, 0, 1)[None]

    def filt(t):
        return F.conv2d(t, win, groups=c)
    mx, my = filt(x), filt(y)
    sxx = filt(x * x) - mx * mx
    syy = filt(y * y) - my * my
    sxy = filt(x * y) - mx * my
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(m.mean())


def _gray_rows(img: np.ndarray, rows: slice | None) -> np.ndarray:
    g = np.asarray(img, np.float64)
    if g.ndim == 3:
        g = g.mean(axis=2)
    return g[g.shape[0] // 2:] if rows is None else g[rows]


def probe_rows(cfg) -> slice:
    """The controllability band: the rows from just below the horizon down a sixth of the image
    (the horizon from the model's camera geometry, config.PlanWarpConfig)."""
    from i2d_sim_bridge.camera import CameraConfig, PinholeCamera

    h = cfg.image_height
    cam = PinholeCamera(CameraConfig(width=cfg.image_width, height=h, fov_deg=cfg.warp.fov_deg,
                                     pitch_deg=cfg.warp.pitch_deg))
    top = min(max(0, int(math.ceil(cam.horizon_row))), h - 1)
    return slice(top, min(h, top + max(2, h // 6)))


def horizontal_shift(a: np.ndarray, b: np.ndarray, max_shift: int | None = None, rows: slice | None = None) -> int:
    """Integer s maximising the normalised cross-correlation of a[:, x] with b[:, x - s] on the given
    rows (default: the lower image halves; grey): s > 0 means a's content lies s pixels to the RIGHT
    of b's. max_shift: default a quarter of the width.

    Ties (e.g. flat images) resolve to the smallest |s|, so featureless images give 0."""
    ga, gb = _gray_rows(a, rows), _gray_rows(b, rows)
    w = ga.shape[1]
    m = max(1, w // 4) if max_shift is None else int(max_shift)
    best, best_s = -np.inf, 0
    for s in sorted(range(-m, m + 1), key=abs):
        if s >= 0:
            pa, pb = ga[:, s:], gb[:, :w - s]
        else:
            pa, pb = ga[:, :w + s], gb[:, -s:]
        pa, pb = pa - pa.mean(), pb - pb.mean()
        den = math.sqrt(float((pa * pa).sum() * (pb * pb).sum()))
        score = float((pa * pb).sum()) / den if den > 1e-12 else 0.0
        if score > best + 1e-9:
            best, best_s = score, s
    return best_s


def probe_shifts(left: np.ndarray, right: np.ndarray, cfg) -> np.ndarray:
    """(N, H) horizontal_shift of each left-trajectory future against the right one (probe band, up to w/2)."""
    rows, m = probe_rows(cfg), cfg.image_width // 2
    return np.array([[horizontal_shift(left[i, k], right[i, k], m, rows) for k in range(left.shape[1])]
                     for i in range(len(left))])


def side_trajectories(horizon: int, dy: float = PROBE_DY, dx: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(left, right): (H, 2) waypoints with a constant Delta Y of +dy / -dy per step."""
    k = np.arange(1, horizon + 1, dtype=np.float32)
    left = np.stack([k * dx, k * dy], axis=1).astype(np.float32)
    right = left.copy()
    right[:, 1] *= -1
    return left, right


# ===================================================================================== data
def load_clips(cfg, bags: str | None = None, clips: str | None = None, max_clips: int = 32,
               stride: int = 1, trajectory: str = 'driven') -> dict[str, np.ndarray]:
    """frames (N, P+1+H, h, w, 3) uint8, trajectory (N, H, 2) float32, rewards (N, H) float32."""
    if clips:
        with np.load(clips) as z:
            out = {k: np.asarray(z[k]) for k in ('frames', 'trajectory', 'rewards')}
        out = {k: v[:max_clips] for k, v in out.items()}
    elif bags:
        from .dataset import BagClipDataset
        ds = BagClipDataset(bags, past_frames=cfg.past_frames, horizon=cfg.horizon,
                            size=(cfg.image_height, cfg.image_width), stride=stride, trajectory=trajectory)
        if len(ds) == 0:
            raise SystemExit(f'no clips in {bags} (skipped bags: {ds.skipped})')
        idx = np.linspace(0, len(ds) - 1, min(max_clips, len(ds))).round().astype(int)
        cs = [ds.clip(int(i)) for i in idx]
        out = {k: np.stack([c[k] for c in cs]) for k in ('frames', 'trajectory', 'rewards')}
    else:
        raise SystemExit('give --bags FOLDER or --clips FILE.npz')
    f, t, r = out['frames'], out['trajectory'].astype(np.float32), out['rewards'].astype(np.float32)
    want = (cfg.clip_frames, cfg.image_height, cfg.image_width, 3)
    if f.dtype != np.uint8 or f.ndim != 5 or tuple(f.shape[1:]) != want:
        raise SystemExit(f'clips frames must be (N, {", ".join(map(str, want))}) uint8, got {f.shape} {f.dtype}')
    if t.shape != (len(f), cfg.horizon, 2) or r.shape != (len(f), cfg.horizon):
        raise SystemExit(f'clips trajectory/rewards must be (N, {cfg.horizon}, 2)/(N, {cfg.horizon}), '
                         f'got {t.shape}/{r.shape}')
    return {'frames': f, 'trajectory': t, 'rewards': r}


# ============================================================================== termination
@torch.no_grad()
def evaluate_termination(model, bags: str, trajectory: str = 'driven', batch: int = 32,
                         threshold: float = 0.5) -> dict:
    """The termination head on every held-out clip's last step (module docstring) -> counts and rates.

    Returns classification_counts (tp, fp, fn, tn, precision, recall, specificity,
    balanced_accuracy) plus 'false_terminations_per_100_steps', 'steps' (judged), 'terminated_episodes',
    'threshold', and 'missed' / 'false_alarms': (bag, episode, step t of the clip) of the errors."""
    from .dataset import BagClipDataset
    from .termination_head import calibrated_probability, classification_counts

    if getattr(model, 'termination_head', None) is None:
        raise ValueError('the model has no termination head (a checkpoint written before it existed)')
    cfg = model.config
    ds = BagClipDataset(bags, past_frames=cfg.past_frames, horizon=cfg.horizon, size=(cfg.image_height, cfg.image_width),
                        stride=1, trajectory=trajectory, episode_ends=True, pad_start=True)
    if len(ds) == 0:
        raise SystemExit(f'no clips in {bags} (skipped bags: {ds.skipped})')
    probs, labels = [], []
    was = model.training
    model.eval()
    for i in range(0, len(ds), batch):
        items = [ds[j] for j in range(i, min(i + batch, len(ds)))]
        clip = torch.stack([it['frames'] for it in items]).to(model.device)
        traj = torch.stack([it['trajectory'] for it in items]).to(model.device)
        _rewards, logits = model.heads(clip, traj)
        probs.append(torch.sigmoid(logits[:, -1].float()).cpu())
        labels.append(torch.stack([it['terminations'][-1] for it in items]))
    model.train(was)
    prob, label = torch.cat(probs), torch.cat(labels)
    out = classification_counts(prob, label, threshold)
    out['false_terminations_per_100_steps'] = 100.0 * out['fp'] / max(1, out['fp'] + out['tn'])
    w = cfg.loss.termination_pos_weight
    cal = classification_counts(calibrated_probability(prob, w), label, threshold)
    cal['false_terminations_per_100_steps'] = 100.0 * cal['fp'] / max(1, cal['fp'] + cal['tn'])
    out.update(steps=len(ds), terminated_episodes=int(label.sum()), threshold=threshold, bags=len(ds.steps),
               pos_weight=w, calibrated=cal)

    def where(mask: torch.Tensor) -> list[list]:
        return [[ds.steps[ds.index[j][0]].name, int(ds.steps[ds.index[j][0]].episode[ds.index[j][1]]),
                 int(ds.index[j][1]), round(float(prob[j]), 4)] for j in torch.nonzero(mask).flatten().tolist()]
    pred = prob >= threshold
    out['missed'] = where(~pred & (label > 0.5))
    out['false_alarms'] = where(pred & (label < 0.5))
    return out


def format_termination(res: dict) -> str:
    def line(r: dict) -> str:
        return (f"precision {r['precision']:.3f} recall {r['recall']:.3f} specificity {r['specificity']:.4f} "
                f"balanced accuracy {r['balanced_accuracy']:.3f} (tp {r['tp']} fp {r['fp']} fn {r['fn']} tn {r['tn']}); "
                f"{r['false_terminations_per_100_steps']:.2f} false terminations per 100 steps")
    return (f"termination head on {res['steps']} held-out steps ({res['terminated_episodes']} terminated episodes, "
            f"{res['bags']} bags), threshold {res['threshold']}: {line(res)}\n"
            f"  calibrated (odds / pos_weight {res['pos_weight']:.1f}): {line(res['calibrated'])}")


# =============================================================================== evaluation
def _imagine(model, ctx: np.ndarray, traj: np.ndarray, seed: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
    """ctx (N, P+1, h, w, 3), traj (N, H, 2) -> frames (N, H, h, w, 3) uint8, rewards (N, H)."""
    fr, rw = [], []
    for i in range(0, len(ctx), batch):
        c = torch.from_numpy(np.ascontiguousarray(ctx[i:i + batch].transpose(0, 1, 4, 2, 3)))
        out = model.imagine(c, torch.from_numpy(traj[i:i + batch]), seed=seed + i)
        fr.append(out['frames'].permute(0, 1, 3, 4, 2).cpu().numpy())
        rw.append(out['rewards'].cpu().numpy())
    return np.concatenate(fr), np.concatenate(rw)


def stride1_plans(traj: np.ndarray, heading_lag_m: float) -> np.ndarray:
    """(N, H, 2) trajectory in step 0's base_link -> (N, H, H, 2): the plan of each step i = 0..H-1 as
    stride-1 imagination gets it, the trajectory's next H waypoints in the frame of its pose i
    (heading by plan_warp.poses_from_waypoints), straight on past its end."""
    from .latent_world_model import pose_in_frame
    from .plan_warp import poses_from_waypoints
    t = torch.from_numpy(np.ascontiguousarray(traj, np.float32))
    n, hz = t.shape[:2]
    poses = torch.cat([torch.zeros(n, 1, 3), poses_from_waypoints(t, heading_lag_m)], dim=1)  # (N, H+1, 3)
    last = poses[:, -1:]
    m = torch.arange(1, hz + 1, dtype=torch.float32).view(1, -1)
    ext = torch.stack([last[..., 0] + m * torch.cos(last[..., 2]), last[..., 1] + m * torch.sin(last[..., 2]),
                       last[..., 2].expand(n, hz)], dim=-1)
    poses = torch.cat([poses, ext], dim=1)  # (N, 2H+1, 3)
    plans = [pose_in_frame(poses[:, i + 1:i + 1 + hz], poses[:, i:i + 1])[..., :2] for i in range(hz)]
    return torch.stack(plans, dim=1).numpy()


def _imagine_stride1(model, ctx: np.ndarray, traj: np.ndarray, seed: int, batch: int) -> np.ndarray:
    """H policy steps of stride-1 imagination (ImaginationEnv's: one imagine per step, its first frame
    slides into the window, the plan re-expressed from the pose reached) -> (N, H, h, w, 3) uint8."""
    cfg = model.config
    plans = stride1_plans(traj, cfg.warp.heading_lag_m)
    partial = getattr(model, 'imagines_latents', False)
    out = []
    for i in range(0, len(ctx), batch):
        window = torch.from_numpy(np.ascontiguousarray(ctx[i:i + batch].transpose(0, 1, 4, 2, 3)))
        frames = []
        for k in range(cfg.horizon):
            kw = {'n_frames': 1} if partial else {}
            f = model.imagine(window, torch.from_numpy(plans[i:i + batch, k]), seed=seed + 1000 * k + i, **kw)['frames'][:, :1]
            frames.append(f)
            window = torch.cat([window[:, 1:], f.to(window.device)], dim=1)
        out.append(torch.cat(frames, dim=1).permute(0, 1, 3, 4, 2).cpu().numpy())
    return np.concatenate(out)


def _per_step(pred: np.ndarray, future: np.ndarray) -> dict[str, np.ndarray]:
    """(N, H, h, w, 3) predicted and recorded futures -> {'psnr', 'ssim'}: (N, H) each."""
    n, hz = future.shape[:2]
    return {name: np.array([[fn(pred[i, k], future[i, k]) for k in range(hz)] for i in range(n)])
            for name, fn in (('psnr', psnr), ('ssim', ssim))}


def _probe(predict, n: int, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Controllability: predict((N, H, 2) trajectories) -> (N, H, h, w, 3) futures, for the left and
    the right probe trajectory; returns (left futures, right futures, probe_shifts)."""
    left, right = side_trajectories(cfg.horizon)
    fl, fr = predict(np.repeat(left[None], n, 0)), predict(np.repeat(right[None], n, 0))
    return fl, fr, probe_shifts(fl, fr, cfg)


def evaluate_model(model, data: dict[str, np.ndarray], seed: int = 0, batch: int = 4) -> dict:
    """Per-step fidelity and controllability of one model; also returns the imagined frames."""
    cfg = model.config
    n_ctx = cfg.context_frames
    ctx, future = data['frames'][:, :n_ctx], data['frames'][:, n_ctx:]
    frames, rewards = _imagine(model, ctx, data['trajectory'], seed, batch)
    fl, fr, shifts = _probe(lambda traj: _imagine(model, ctx, traj, seed, batch)[0], len(ctx), cfg)
    return {**_per_step(frames, future), 'reward_err': np.abs(rewards - data['rewards']), 'shift': shifts,
            'frames': frames, 'left': fl, 'right': fr}


def evaluate_copy_last(data: dict[str, np.ndarray], n_ctx: int) -> dict:
    """The trivial reference: every future frame predicted as the last context frame (no model).

    A world model is useful only where it beats this; reward error and controllability do not
    apply (NaN / 0 shift)."""
    future = data['frames'][:, n_ctx:]
    n, hz = future.shape[:2]
    pred = np.broadcast_to(data['frames'][:, n_ctx - 1:n_ctx], future.shape)
    return {**_per_step(pred, future), 'reward_err': np.full((n, hz), np.nan), 'shift': np.zeros((n, hz))}


def evaluate_plan_warp(data: dict[str, np.ndarray], cfg) -> dict:
    """The geometric reference: future frame k = the current frame warped to the trajectory's pose k
    (plan_warp.PlanWarp with cfg.warp; the current frame where the warp has no source). No reward."""
    from .plan_warp import PlanWarp
    from .world_model import frames_to_float, frames_to_uint8

    n_ctx = cfg.context_frames
    warp = PlanWarp(cfg.warp, cfg.image_height, cfg.image_width)
    cur = frames_to_float(torch.from_numpy(np.ascontiguousarray(data['frames'][:, n_ctx - 1].transpose(0, 3, 1, 2))))

    def predict(traj: np.ndarray) -> np.ndarray:
        x = warp.predict(cur, torch.from_numpy(np.ascontiguousarray(traj, np.float32)))
        return frames_to_uint8(x).permute(0, 1, 3, 4, 2).numpy()

    future = data['frames'][:, n_ctx:]
    n, hz = future.shape[:2]
    frames = predict(data['trajectory'])
    _fl, _fr, shifts = _probe(predict, n, cfg)
    return {**_per_step(frames, future), 'reward_err': np.full((n, hz), np.nan), 'shift': shifts, 'frames': frames}


def plot_fidelity(fid: list[dict], ctl: list[dict], path: Path) -> None:
    """PNG: PSNR, SSIM, reward error and controllability (fraction correct) per horizon step."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    panels = [('psnr_db', 'PSNR (dB)', fid), ('ssim', 'SSIM', fid), ('reward_abs_err', '|r_hat - r|', fid),
              ('frac_correct', 'controllability: fraction correct', ctl)]
    colors = {name: f'C{i}' for i, name in enumerate(dict.fromkeys(r['model'] for r in fid + ctl))}
    for ax, (key, title, rows) in zip(axes, panels):
        for name in dict.fromkeys(r['model'] for r in rows):
            pts = [(r['step'], r[key]) for r in rows if r['model'] == name and np.isfinite(r[key])]
            if pts and not (key == 'frac_correct' and name == 'copy_last'):
                ax.plot(*zip(*pts), marker='o', ms=3, label=name, color=colors[name])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('horizon step k (policy steps ahead)', fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    tmp = str(path) + '.tmp.png'
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def summary_rows(name: str, res: dict) -> tuple[list[dict], list[dict]]:
    fid, ctl = [], []
    n, hz = res['psnr'].shape
    for k in range(hz):
        fid.append({'model': name, 'step': k + 1, 'psnr_db': float(np.mean(res['psnr'][:, k])),  # inf if any identical
                    'ssim': float(res['ssim'][:, k].mean()), 'reward_abs_err': float(res['reward_err'][:, k].mean()),
                    'n_clips': n})
        s = res['shift'][:, k]
        ctl.append({'model': name, 'step': k + 1, 'mean_shift_px': float(s.mean()),
                    'frac_correct': float((s > 0).mean()), 'frac_wrong': float((s < 0).mean()), 'n_clips': n})
    return fid, ctl


def _write_csv(path: Path, rows: list[dict]) -> None:
    tmp = path.with_suffix(path.suffix + '.tmp')
    with open(tmp, 'w', newline='') as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (f'{v:.4f}' if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def case_picture(context: np.ndarray, truth: np.ndarray, rows: list[tuple[str, np.ndarray]], scale: int = 2) -> np.ndarray:
    """One RGB picture: row 0 = context frames | ground-truth future; each further row = a label
    column, blanks under the context, then that row's H imagined frames."""
    import cv2

    n_ctx, (h, w) = len(context), context.shape[1:3]
    gap, label_w = 2, 96
    cols = n_ctx + len(truth)
    width = label_w + cols * (w * scale + gap) + gap  # one extra gap between context and future
    all_rows = [('context | truth', np.concatenate([context, truth]))] + [
        (lbl, np.concatenate([np.full_like(context, 255), fr])) for lbl, fr in rows]
    row_h = h * scale + gap
    out = np.full((len(all_rows) * row_h + gap, width, 3), 255, np.uint8)
    for r, (lbl, frames) in enumerate(all_rows):
        y0 = gap + r * row_h
        cv2.putText(out, lbl, (2, y0 + row_h // 2 + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for c, f in enumerate(frames):
            if r > 0 and c < n_ctx:
                continue
            x0 = label_w + c * (w * scale + gap) + (gap if c >= n_ctx else 0)
            out[y0:y0 + h * scale, x0:x0 + w * scale] = np.kron(f, np.ones((scale, scale, 1), np.uint8))
    return out


def save_png(path: Path, rgb: np.ndarray) -> None:
    import cv2
    tmp = str(path) + '.tmp.png'
    cv2.imwrite(tmp, rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    os.replace(tmp, path)


def format_table(fid: list[dict], ctl: list[dict]) -> str:
    lines = [f'{"model":<15}{"step":>5}{"PSNR dB":>9}{"SSIM":>8}{"|dr|":>8}{"shift px":>10}{"ok":>6}{"wrong":>7}']
    for a, b in zip(fid, ctl):
        lines.append(f'{a["model"]:<15}{a["step"]:>5}{a["psnr_db"]:>9.2f}{a["ssim"]:>8.3f}{a["reward_abs_err"]:>8.3f}'
                     f'{b["mean_shift_px"]:>10.2f}{b["frac_correct"]:>6.2f}{b["frac_wrong"]:>7.2f}')
    return '\n'.join(lines)


@entry_point('evaluate_fidelity')
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--checkpoint', help='DiffDreamer checkpoint')
    ap.add_argument('--baseline', help='autoregressive baseline checkpoint')
    ap.add_argument('--bags', help='folder of held-out rosbags (dataset.BagClipDataset)')
    ap.add_argument('--clips', help='.npz with frames (N, P+1+H, h, w, 3) uint8, trajectory (N, H, 2), rewards (N, H)')
    ap.add_argument('--out', required=True, help='output folder (CSV + PNGs)')
    ap.add_argument('--max-clips', type=int, default=32)
    ap.add_argument('--stride', type=int, default=5, help='policy steps between clip starts (bags)')
    ap.add_argument('--pictures', type=int, default=4, help='case pictures to save')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--batch', type=int, default=4)
    ap.add_argument('--threads', type=int, default=0, help='torch threads (0 = default)')
    ap.add_argument('--guidance', type=float, default=None,
                    help="DiffDreamer's classifier-free guidance scale on the trajectory (edm.guidance_scale; "
                         "default: the checkpoint's; > 1 needs a model trained with trajectory dropout, 2x cost)")
    ap.add_argument('--steps', type=int, default=None,
                    help="denoising steps per imagine of both models (edm.n_sampling_steps; default: each checkpoint's)")
    ap.add_argument('--no-copy-last', action='store_true',
                    help="leave out the 'copy_last' reference (the last context frame as every future frame)")
    ap.add_argument('--no-plan-warp', action='store_true',
                    help="leave out the 'plan_warp' reference (the current frame warped to the trajectory's poses)")
    ap.add_argument('--trajectory', choices=('driven', 'plan'), default='driven',
                    help="--bags: condition each clip on the path driven over its horizon (from odom) or the plan of its step t")
    ap.add_argument('--termination-only', action='store_true',
                    help='--bags: evaluate only the termination head of --checkpoint (no imagination, no references)')
    ap.add_argument('--threshold', type=float, default=0.5, help='termination probability that ends an episode')
    ap.add_argument('--stride1', action='store_true',
                    help='also the H steps of stride-1 imagination (one imagine per step, the first frame kept, '
                         'the plan re-expressed from each reached pose) against the recorded future: stride1.csv')
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from .autoregressive import AutoregressiveWorldModel
    from .world_model import DiffDreamer

    def set_edm(model, **changes) -> None:  # sampler settings are runtime keys: the weights do not change
        model.config = dataclasses.replace(model.config, edm=dataclasses.replace(model.config.edm, **changes))

    models = []
    if args.checkpoint:
        from .checkpoint import stored_kind
        from .latent_world_model import LatentWorldModel
        latent = stored_kind(args.checkpoint) == LatentWorldModel.kind
        dd = (LatentWorldModel if latent else DiffDreamer).load(args.checkpoint).eval()
        if args.guidance is not None:
            set_edm(dd, guidance_scale=float(args.guidance))
        models.append(('latent' if latent else 'diffdreamer', dd))
    if args.baseline:
        models.append(('autoregressive', AutoregressiveWorldModel.load(args.baseline).eval()))
    if not models:
        ap.error('give --checkpoint and/or --baseline')
    if args.steps is not None:
        if args.steps < 1:
            ap.error('--steps must be >= 1')
        for _name, m in models:
            set_edm(m, n_sampling_steps=args.steps)
    cfg = models[0][1].config
    if args.termination_only:
        if not args.bags:
            ap.error('--termination-only needs --bags')
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for name, m in models:
            res = evaluate_termination(m, args.bags, args.trajectory, threshold=args.threshold)
            (out / f'termination_{name}.json').write_text(json.dumps(res, indent=1))
            print(f'{name}: {format_termination(res)}')
        return 0
    for name, m in models[1:]:
        mc = m.config
        if (mc.context_frames, mc.horizon, mc.frame_shape) != (cfg.context_frames, cfg.horizon, cfg.frame_shape):
            ap.error(f'{name} has P+1/H/frame shape {mc.context_frames}/{mc.horizon}/{mc.frame_shape}, '
                     f'the first model {cfg.context_frames}/{cfg.horizon}/{cfg.frame_shape}')
    data = load_clips(cfg, args.bags, args.clips, args.max_clips, args.stride, args.trajectory)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, fid, ctl = {}, [], []
    for name, m in models:
        results[name] = evaluate_model(m, data, args.seed, args.batch)
        a, b = summary_rows(name, results[name])
        fid += a
        ctl += b
    if not args.no_copy_last:
        a, b = summary_rows('copy_last', evaluate_copy_last(data, cfg.context_frames))
        fid += a
        ctl += b
    warp_res = None
    if not args.no_plan_warp:
        warp_res = evaluate_plan_warp(data, cfg)
        a, b = summary_rows('plan_warp', warp_res)
        fid += a
        ctl += b
    _write_csv(out / 'fidelity.csv', fid)
    _write_csv(out / 'controllability.csv', ctl)
    try:
        plot_fidelity(fid, ctl, out / 'fidelity.png')
    except ImportError as exc:  # matplotlib missing: the CSVs are the record
        print(f'no fidelity.png ({exc})')
    n_ctx = cfg.context_frames
    for i in range(min(args.pictures, len(data['frames']))):
        rows = [(f'{n} (recorded)', r['frames'][i]) for n, r in results.items()]
        first = next(iter(results))
        rows += [(f'{first} left', results[first]['left'][i]), (f'{first} right', results[first]['right'][i])]
        if warp_res is not None:
            rows.append(('plan_warp (recorded)', warp_res['frames'][i]))
        save_png(out / f'case_{i}.png', case_picture(data['frames'][i, :n_ctx], data['frames'][i, n_ctx:], rows))
    print(f'{len(data["frames"])} held-out clips, P+1 = {n_ctx}, H = {cfg.horizon}, '
          f'{cfg.image_width}x{cfg.image_height}; shift = left future vs right future (+ = correct)')
    print(format_table(fid, ctl))
    print(f'wrote {out / "fidelity.csv"}, {out / "controllability.csv"}, case_*.png')
    if args.stride1:
        rows = []
        for name, m in models:
            per = _per_step(_imagine_stride1(m, data['frames'][:, :n_ctx], data['trajectory'], args.seed, args.batch),
                            data['frames'][:, n_ctx:])
            for k in range(cfg.horizon):
                rows.append({'model': name, 'step': k + 1, 'psnr_db': round(float(per['psnr'][:, k].mean()), 4),
                             'ssim': round(float(per['ssim'][:, k].mean()), 4), 'n_clips': len(per['psnr'])})
        _write_csv(out / 'stride1.csv', rows)
        print('stride-1 imagination (one imagine per step, first frame kept), PSNR dB / SSIM per step:')
        for name, _m in models:
            print(f'{name:14s} ' + ' '.join(f"{r['psnr_db']:6.2f}/{r['ssim']:.3f}" for r in rows if r['model'] == name))
        print(f'wrote {out / "stride1.csv"}')
    if args.bags:
        for name, m in models:
            if getattr(m, 'termination_head', None) is not None:
                res = evaluate_termination(m, args.bags, args.trajectory, threshold=args.threshold)
                (out / f'termination_{name}.json').write_text(json.dumps(res, indent=1))
                print(f'{name}: {format_termination(res)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
