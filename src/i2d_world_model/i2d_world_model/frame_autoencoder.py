"""A small convolutional frame autoencoder: the latent space of the `latent` world model.

    ae = FrameAutoencoder(LatentConfig())               # 3 x 64 x 64 rgb8 <-> C x 16 x 16
    z = ae.encode(frames)        # (N, 3, h, w) uint8 (or float in [-1, 1]) -> (N, C, h/f, w/f) float
    x = ae.decode(z)             # -> (N, 3, h, w) float in [-1, 1] (not clamped)
    ae.frames(z)                 # -> (N, 3, h, w) uint8

SVD and Vista, the paper's DiffDreamer bases, diffuse in the latent space of an image autoencoder;
here the reason is the CPU: a 64 x 64 frame as a 16 x 16 latent costs the denoiser what a 16 x 16
image does (docs/world_model_training.md, "Imagination cheaper than the simulator").

- Architecture: pixel-unshuffle by 2 (12 x 32 x 32), two 3x3 convs, one 4x4 stride-2 conv to
  h/4 x w/4, two 3x3 convs to C channels; the decoder mirrors it with a 4x4 stride-2 transposed
  conv and a pixel-shuffle. Deterministic (no KL term): the latents are standardised per channel
  with the training set's mean and standard deviation (`shift`, `scale` buffers, set by
  `fit_normalisation`) and multiplied by `latent_std` (the EDM sigma_data, 0.5), so the diffusion
  model sees latents with the spread its preconditioning assumes.
- Training (`train_autoencoder` below, `python -m i2d_world_model.frame_autoencoder`): L1 + MSE
  on the recorded frames, with Gaussian noise of `noise_std` (in normalised units) added to the
  latents before decoding, so that the decoder also renders the slightly-off latents a sampler
  produces. Frozen afterwards: the world model stores its weights and never trains them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .config import LatentConfig


class FrameAutoencoder(nn.Module):
    """3 x h x w frames <-> C x h/4 x w/4 standardised latents (module docstring)."""

    def __init__(self, cfg: LatentConfig):
        super().__init__()
        self.cfg = cfg
        c1, c2 = cfg.ae_channels
        C = cfg.channels
        self.enc = nn.Sequential(
            nn.Conv2d(12, c1, 3, padding=1), nn.SiLU(), nn.Conv2d(c1, c1, 3, padding=1), nn.SiLU(),
            nn.Conv2d(c1, c2, 4, stride=2, padding=1), nn.SiLU(), nn.Conv2d(c2, c2, 3, padding=1), nn.SiLU(),
            nn.Conv2d(c2, C, 3, padding=1))
        self.dec = nn.Sequential(
            nn.Conv2d(C, c2, 3, padding=1), nn.SiLU(), nn.Conv2d(c2, c2, 3, padding=1), nn.SiLU(),
            nn.ConvTranspose2d(c2, c1, 4, stride=2, padding=1), nn.SiLU(), nn.Conv2d(c1, c1, 3, padding=1), nn.SiLU(),
            nn.Conv2d(c1, 12, 3, padding=1))
        self.register_buffer('shift', torch.zeros(C))
        self.register_buffer('scale', torch.ones(C))

    @property
    def factor(self) -> int:
        """Pixels per latent cell along each side."""
        return 4

    def _raw_encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.enc(F.pixel_unshuffle(x, 2))

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, h, w) uint8 or float in [-1, 1] -> (N, C, h/4, w/4) standardised latents x latent_std."""
        x = frames.float() / 127.5 - 1.0 if frames.dtype == torch.uint8 else frames
        z = self._raw_encode(x)
        return (z - self.shift.view(1, -1, 1, 1)) / self.scale.view(1, -1, 1, 1) * self.cfg.latent_std

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(N, C, h/4, w/4) latents (as `encode` gives them) -> (N, 3, h, w) float, ~[-1, 1]."""
        raw = z / self.cfg.latent_std * self.scale.view(1, -1, 1, 1) + self.shift.view(1, -1, 1, 1)
        return F.pixel_shuffle(self.dec(raw), 2)

    def frames(self, z: torch.Tensor) -> torch.Tensor:
        """(N, C, h/4, w/4) latents -> (N, 3, h, w) uint8 frames."""
        return ((self.decode(z).clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)

    @torch.no_grad()
    def fit_normalisation(self, frames: torch.Tensor, batch: int = 256) -> None:
        """Set `shift` / `scale` to the per-channel mean / std of the raw latents of (N, 3, h, w) uint8 frames."""
        zs = [self._raw_encode(frames[i:i + batch].float() / 127.5 - 1.0) for i in range(0, len(frames), batch)]
        z = torch.cat(zs).transpose(0, 1).flatten(1)  # (C, N*h*w)
        self.shift.copy_(z.mean(dim=1))
        self.scale.copy_(z.std(dim=1).clamp_min(1e-6))

    def reconstruction_loss(self, frames: torch.Tensor, noise_std: float = 0.0,
                            generator: torch.Generator | None = None) -> torch.Tensor:
        """L1 + MSE of decode(encode(frames) [+ noise]) against (N, 3, h, w) uint8 frames (in [-1, 1] units)."""
        x = frames.float() / 127.5 - 1.0
        z = self.encode(x)
        if noise_std > 0:
            z = z + noise_std * self.cfg.latent_std * torch.randn(z.shape, generator=generator, device=z.device)
        y = self.decode(z)
        return F.l1_loss(y, x) + F.mse_loss(y, x)


def psnr_uint8(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of two uint8 tensors (mean squared error over all of them)."""
    mse = (a.float() - b.float()).pow(2).mean().item()
    return float('inf') if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)


def recorded_frames(bags: str, size: tuple[int, int]) -> torch.Tensor:
    """(N, 3, h, w) uint8: every recorded policy-step frame of the bags (dataset.BagClipDataset's cache)."""
    from .dataset import BagClipDataset, resize_frames
    ds = BagClipDataset(bags, size=None)
    frames = [resize_frames(s.frames[s.has_frame], size) for s in ds.steps if s.has_frame.any()]
    if not frames:
        raise SystemExit(f'no frames in {bags}')
    return torch.from_numpy(np.ascontiguousarray(np.concatenate(frames).transpose(0, 3, 1, 2)))


def train_autoencoder(frames: torch.Tensor, cfg: LatentConfig, minutes: float, steps: int, batch: int = 32,
                      lr: float = 1e-3, noise_std: float = 0.05, seed: int = 0, log=print,
                      heldout: torch.Tensor | None = None, init: FrameAutoencoder | None = None
                      ) -> tuple[FrameAutoencoder, list[dict]]:
    """Train a FrameAutoencoder on (N, 3, h, w) uint8 frames for `steps` or `minutes` (whichever ends
    first); its normalisation is fitted to the frames first and again at the end; `init`: continue
    training that one (a fresh optimizer). Returns (model, log rows)."""
    torch.manual_seed(seed)
    ae = FrameAutoencoder(cfg) if init is None else init
    ae.train()
    if init is None:
        ae.fit_normalisation(frames[:1024])
    opt = torch.optim.AdamW(ae.parameters(), lr=lr, weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    t0, rows = time.monotonic(), []
    for step in range(1, steps + 1):
        idx = torch.randint(len(frames), (batch,), generator=gen)
        loss = ae.reconstruction_loss(frames[idx], noise_std, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        done = step == steps or (minutes > 0 and time.monotonic() - t0 >= minutes * 60)
        if step % 50 == 0 or done:
            row = {'step': step, 'time_s': round(time.monotonic() - t0, 1), 'loss': float(loss.detach())}
            if heldout is not None and (step % 200 == 0 or done):
                row['heldout_psnr_db'] = reconstruction_psnr(ae, heldout)
            rows.append(row)
            log(json.dumps(row))
        if done:
            break
    ae.fit_normalisation(frames)   # the final encoder's statistics (the decoder undoes them exactly)
    return ae.eval(), rows


@torch.no_grad()
def reconstruction_psnr(ae: FrameAutoencoder, frames: torch.Tensor, batch: int = 256) -> float:
    """PSNR dB of the autoencoder's uint8 round trip over (N, 3, h, w) uint8 frames."""
    was = ae.training
    ae.eval()
    out = torch.cat([ae.frames(ae.encode(frames[i:i + batch])) for i in range(0, len(frames), batch)])
    ae.train(was)
    return psnr_uint8(out, frames)


def save_autoencoder(path: str | Path, ae: FrameAutoencoder, extra: dict | None = None) -> None:
    """Atomic checkpoint {'format': 'i2d_frame_autoencoder', 'config', 'state_dict', 'extra'} (weights_only safe)."""
    from i2d_common.atomic import atomic_torch_save
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({'format': 'i2d_frame_autoencoder', 'config': ae.cfg.to_dict(),
                       'state_dict': {k: v.detach().cpu() for k, v in ae.state_dict().items()},
                       'extra': dict(extra or {})}, Path(path))


def load_autoencoder(path: str | Path) -> FrameAutoencoder:
    """Read a save_autoencoder file (torch.load(weights_only=True))."""
    payload = torch.load(path, map_location='cpu', weights_only=True)
    if not isinstance(payload, dict) or payload.get('format') != 'i2d_frame_autoencoder':
        raise ValueError(f'{path} is not a frame-autoencoder checkpoint')
    ae = FrameAutoencoder(LatentConfig.from_dict(payload['config']))
    ae.load_state_dict(payload['state_dict'])
    return ae.eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description='Train the frame autoencoder of the latent world model.')
    ap.add_argument('--bags', default='data/term/train')
    ap.add_argument('--heldout', default='', help='bags to report the round trip PSNR on')
    ap.add_argument('--out', default='runs/ae/latent')
    ap.add_argument('--size', type=int, nargs=2, default=(64, 64), metavar=('H', 'W'))
    ap.add_argument('--preset', default='latent', help="the world-model preset whose config.latent to train")
    ap.add_argument('--minutes', type=float, default=10.0)
    ap.add_argument('--steps', type=int, default=100_000)
    ap.add_argument('--batch', type=int, default=32)
    ap.add_argument('--lr', type=float, default=1e-3)
    ap.add_argument('--noise-std', type=float, default=0.05)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--init', default='', help='continue training this autoencoder.pt (a fresh optimizer)')
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    init = load_autoencoder(args.init) if args.init else None
    from . import config as C
    cfg = init.cfg if init is not None else C.PRESETS[args.preset]().latent
    frames = recorded_frames(args.bags, tuple(args.size))
    held = recorded_frames(args.heldout, tuple(args.size)) if args.heldout else None
    print(f'frame_autoencoder: {len(frames)} training frames' + (f', {len(held)} held out' if held is not None else ''),
          flush=True)
    ae, rows = train_autoencoder(frames, cfg, args.minutes, args.steps, args.batch, args.lr, args.noise_std,
                                 args.seed, log=lambda s: print(s, flush=True), heldout=held, init=init)
    prior = (torch.load(args.init, weights_only=True).get('extra', {}).get('steps', 0) if args.init else 0)
    extra = {'steps': prior + rows[-1]['step'], 'bags': args.bags, 'train_psnr_db': reconstruction_psnr(ae, frames[:2048])}
    if held is not None:
        extra['heldout_psnr_db'] = reconstruction_psnr(ae, held)
    out = Path(args.out)
    save_autoencoder(out / 'autoencoder.pt', ae, extra)
    (out / 'log.json').write_text(json.dumps({'args': vars(args), 'rows': rows, 'extra': extra}, indent=1))
    print(f'frame_autoencoder: {json.dumps(extra)} -> {out / "autoencoder.pt"}', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
