"""fast_path 'native': the DPA's K DDIM steps over the temporal U-Net in one C call.

At batch 1 the sampler is per-op overhead bound: a U-Net step is ~85 small torch ops (14
convolutions over 5-10 positions, GroupNorm, Mish, FiLM, ...) and K = 50 steps are ~4 000 op
dispatches per plan, even in one frozen TorchScript graph (``unrolled``). Here the whole loop, the
DDIM update included, runs as one call into a small C kernel (:data:`C_SOURCE`), compiled at first
use with the machine's C compiler (``cc``, or ``$CC``; ``-O3``, AVX2 + FMA where the CPU has them)
and cached by the hash of source and flags (``$I2D_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/i2d_policy`` or ``~/.cache/i2d_policy``, else the temp dir). No torch headers:
it is loaded with ctypes and compiles in about a second.

The network is read from the :class:`~i2d_policy.unet1d.UNet1D` modules into a program of five op
kinds (conv, transposed conv, GroupNorm + Mish [+ FiLM], add, channel concat) over a float arena,
mirroring :meth:`UNet1D.forward_with_film` step by step; the weights are copied (re-laid out
channels-last) and baked in: rebuild after a parameter update. The FiLM of all K steps is split
into its step part (a constant of the sampler, computed once) and its state part (one small matrix
product per plan): the same sum in another order. Only the order of float operations differs from
the torch path (and Mish uses e^x (e^x + 2) / (e^x (e^x + 2) + 2) = tanh(softplus(x)) with a
polynomial e^x); :class:`NativeDDIM` is checked against the torch sampler at start by the planner
(``DPAPlanner``), and a U-Net it cannot read (another module type), a missing compiler or a failed
build raises :class:`NativeUnavailable` so the caller falls back to the TorchScript paths.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import struct
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .ddim import DDIMSampler
from .unet1d import Conv1dBlock, ResidualBlock, UNet1D, sinusoidal_embedding

OP_CONV, OP_CONVT, OP_GN_MISH, OP_ADD, OP_CAT = 1, 2, 3, 4, 5
REC = 16
MAX_CHANNELS = 1024
MAX_PLAN = 4096


class NativeUnavailable(RuntimeError):
    """The native path cannot run here (no compiler, a failed build, an unsupported network)."""


C_SOURCE = r'''/* The DPA's K-step DDIM loop over the temporal U-Net in one C call (fast_path 'native').
 *
 * Built and loaded by native_sampler.py (ctypes; no torch headers). The network is given as a
 * small program of ops over a float arena, built in Python from the UNet1D modules; every
 * activation is channels-last (row l of length C: a[l * C + c]), so the inner loops run over
 * output channels, contiguous in the re-laid-out weights.
 *
 * The maths is that of UNet1D.forward_with_film and DDIMSampler._mean_fast; only the order of
 * float operations differs (a float-rounding difference, checked against the torch path).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __AVX2__
#include <immintrin.h>
#endif

enum { OP_CONV = 1, OP_CONVT = 2, OP_GN_MISH = 3, OP_ADD = 4, OP_CAT = 5 };
#define REC 16 /* ints per op record */

/* mish(x) = x tanh(softplus(x)) = x n / (n + 2) with n = e^x (e^x + 2); x > 20 gives x. */
static inline float mish1(float x) {
    if (x > 20.0f) return x;
    float e = expf(x);
    float n = e * (e + 2.0f);
    return x * n / (n + 2.0f);
}

#ifdef __AVX2__
/* e^x for x in [-88, 20] (Cephes expf: range reduction by ln 2, degree-5 polynomial). */
static inline __m256 exp8(__m256 x) {
    const __m256 log2e = _mm256_set1_ps(1.44269504088896341f);
    const __m256 c1 = _mm256_set1_ps(0.693359375f), c2 = _mm256_set1_ps(-2.12194440e-4f);
    x = _mm256_max_ps(x, _mm256_set1_ps(-87.0f));
    __m256 n = _mm256_round_ps(_mm256_mul_ps(x, log2e), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    __m256 r = _mm256_sub_ps(x, _mm256_mul_ps(n, c1));
    r = _mm256_sub_ps(r, _mm256_mul_ps(n, c2));
    __m256 p = _mm256_set1_ps(1.9875691500e-4f);
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507e-3f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073e-3f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894e-2f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459e-1f));
    p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201e-1f));
    __m256 r2 = _mm256_mul_ps(r, r);
    p = _mm256_fmadd_ps(p, r2, _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
    __m256i k = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
    return _mm256_mul_ps(p, _mm256_castsi256_ps(k));
}

static inline __m256 mish8(__m256 x) {
    __m256 big = _mm256_cmp_ps(x, _mm256_set1_ps(20.0f), _CMP_GT_OQ);
    __m256 e = exp8(_mm256_min_ps(x, _mm256_set1_ps(20.0f)));
    __m256 n = _mm256_mul_ps(e, _mm256_add_ps(e, _mm256_set1_ps(2.0f)));
    __m256 y = _mm256_div_ps(_mm256_mul_ps(x, n), _mm256_add_ps(n, _mm256_set1_ps(2.0f)));
    return _mm256_blendv_ps(y, x, big);
}
#endif

/* out (L_out, C_out) = bias + conv1d(in (L_in, C_in)); w is (K, C_in, C_out). */
static void conv(const float *restrict in, float *restrict out, int L_in, int C_in, int C_out, int K,
                 int stride, int pad, const float *restrict w, const float *restrict b) {
    int L_out = (L_in + 2 * pad - K) / stride + 1;
    for (int lo = 0; lo < L_out; ++lo) {
        float *o = out + (size_t)lo * C_out;
        if (b) memcpy(o, b, sizeof(float) * C_out); else memset(o, 0, sizeof(float) * C_out);
        for (int k = 0; k < K; ++k) {
            int li = lo * stride - pad + k;
            if (li < 0 || li >= L_in) continue;
            const float *x = in + (size_t)li * C_in;
            const float *wk = w + (size_t)k * C_in * C_out;
            int ci = 0;
            for (; ci + 4 <= C_in; ci += 4) { /* four input channels per pass over the row */
                const float x0 = x[ci], x1 = x[ci + 1], x2 = x[ci + 2], x3 = x[ci + 3];
                const float *w0 = wk + (size_t)ci * C_out, *w1 = w0 + C_out, *w2 = w1 + C_out, *w3 = w2 + C_out;
                for (int co = 0; co < C_out; ++co)
                    o[co] += x0 * w0[co] + x1 * w1[co] + x2 * w2[co] + x3 * w3[co];
            }
            for (; ci < C_in; ++ci) {
                const float xv = x[ci];
                const float *wr = wk + (size_t)ci * C_out;
                for (int co = 0; co < C_out; ++co) o[co] += xv * wr[co];
            }
        }
    }
}

/* Transposed conv1d: out (L_out, C_out), w is (K, C_in, C_out); L_out = (L_in-1) s - 2 p + K. */
static void convt(const float *restrict in, float *restrict out, int L_in, int C_in, int C_out, int K,
                  int stride, int pad, const float *restrict w, const float *restrict b) {
    int L_out = (L_in - 1) * stride - 2 * pad + K;
    for (int lo = 0; lo < L_out; ++lo) {
        float *o = out + (size_t)lo * C_out;
        if (b) memcpy(o, b, sizeof(float) * C_out); else memset(o, 0, sizeof(float) * C_out);
        for (int k = 0; k < K; ++k) {
            int num = lo + pad - k; /* = li * stride */
            if (num < 0 || num % stride) continue;
            int li = num / stride;
            if (li >= L_in) continue;
            const float *x = in + (size_t)li * C_in;
            const float *wk = w + (size_t)k * C_in * C_out;
            for (int ci = 0; ci < C_in; ++ci) {
                const float xv = x[ci];
                const float *wr = wk + (size_t)ci * C_out;
                for (int co = 0; co < C_out; ++co) o[co] += xv * wr[co];
            }
        }
    }
}

/* In place: GroupNorm (G groups of C / G channels, over all L), Mish, then FiLM h * scale + shift
 * where scale / shift are given (NULL: none). */
static void gn_mish(float *a, int L, int C, int G, float eps, const float *gamma, const float *beta,
                    const float *scale, const float *shift, float *tmp_scale, float *tmp_shift) {
    int cg = C / G;
    for (int g = 0; g < G; ++g) {
        double s = 0.0, ss = 0.0;
        for (int l = 0; l < L; ++l)
            for (int c = g * cg; c < (g + 1) * cg; ++c) { double v = a[(size_t)l * C + c]; s += v; }
        double n = (double)L * cg, mean = s / n;
        for (int l = 0; l < L; ++l)
            for (int c = g * cg; c < (g + 1) * cg; ++c) { double d = a[(size_t)l * C + c] - mean; ss += d * d; }
        float rstd = (float)(1.0 / sqrt(ss / n + (double)eps));
        float m = (float)mean;
        for (int c = g * cg; c < (g + 1) * cg; ++c) { /* y = x * A + B per channel */
            float A = rstd * gamma[c];
            tmp_scale[c] = A;
            tmp_shift[c] = beta[c] - m * A;
        }
    }
    for (int l = 0; l < L; ++l) {
        float *row = a + (size_t)l * C;
        int c = 0;
#ifdef __AVX2__
        for (; c + 8 <= C; c += 8) {
            __m256 v = _mm256_fmadd_ps(_mm256_loadu_ps(row + c), _mm256_loadu_ps(tmp_scale + c),
                                       _mm256_loadu_ps(tmp_shift + c));
            v = mish8(v);
            if (scale) v = _mm256_fmadd_ps(v, _mm256_loadu_ps(scale + c), _mm256_loadu_ps(shift + c));
            _mm256_storeu_ps(row + c, v);
        }
#endif
        for (; c < C; ++c) {
            float v = mish1(row[c] * tmp_scale[c] + tmp_shift[c]);
            row[c] = scale ? v * scale[c] + shift[c] : v;
        }
    }
}

static void run_net(const int32_t *prog, int n_ops, const float *wts, float *arena, const float *film) {
    float tmp_scale[1024], tmp_shift[1024];
    for (int i = 0; i < n_ops; ++i) {
        const int32_t *r = prog + (size_t)i * REC;
        switch (r[0]) {
        case OP_CONV:
        case OP_CONVT: {
            const float *b = r[11] >= 0 ? wts + r[11] : NULL;
            (r[0] == OP_CONV ? conv : convt)(arena + r[1], arena + r[3], r[4], r[5], r[6], r[7], r[8], r[9],
                                             wts + r[10], b);
            break;
        }
        case OP_GN_MISH: {
            float eps;
            memcpy(&eps, &r[8], sizeof eps);
            gn_mish(arena + r[1], r[4], r[5], r[6], eps, wts + r[10], wts + r[11],
                    r[12] >= 0 ? film + r[12] : NULL, r[13] >= 0 ? film + r[13] : NULL, tmp_scale, tmp_shift);
            break;
        }
        case OP_ADD: {
            const float *a = arena + r[1], *b = arena + r[2];
            float *c = arena + r[3];
            for (int j = 0; j < r[4]; ++j) c[j] = a[j] + b[j];
            break;
        }
        case OP_CAT: { /* c[l] = [a[l] (C1), b[l] (C2)] */
            int L = r[4], c1 = r[5], c2 = r[6];
            for (int l = 0; l < L; ++l) {
                memcpy(arena + r[3] + (size_t)l * (c1 + c2), arena + r[1] + (size_t)l * c1, sizeof(float) * c1);
                memcpy(arena + r[3] + (size_t)l * (c1 + c2) + c1, arena + r[2] + (size_t)l * c2, sizeof(float) * c2);
            }
            break;
        }
        }
    }
}

int i2d_max_channels(void) { return 1024; }

/* One network call: x (H, nb) -> eps (H, nb), with the FiLM row `film` (F). */
void i2d_unet_eps(const int32_t *prog, int n_ops, const float *wts, float *arena, int in_off, int out_off,
                  int H, int Hp, int nb, const float *film, const float *x, float *eps) {
    memset(arena + in_off, 0, sizeof(float) * Hp * nb);
    memcpy(arena + in_off, x, sizeof(float) * H * nb);
    run_net(prog, n_ops, wts, arena, film);
    memcpy(eps, arena + out_off, sizeof(float) * H * nb);
}

/* The K DDIM steps of DDIMSampler.sample (no chain): x (H, nb) in = the initial noise, out = the
 * plan. films (K, F); coefs (K, 7): sqrt_1m_ab, inv_sqrt_ab, sqrt_ab, inv_sqrt_1m_ab,
 * sqrt_ab_prev, dir_coef, std; noise (K, H, nb) or NULL (eta = 0). */
void i2d_ddim_sample(const int32_t *prog, int n_ops, const float *wts, float *arena, int in_off, int out_off,
                     int H, int Hp, int nb, int K, int F, const float *films, const float *coefs,
                     const float *noise, float x0_clip, float eps_clip, float final_clip, float *x) {
    int n = H * nb;
    float eps[4096], x0[4096];
    if (n > 4096) return;
    for (int i = 0; i < K; ++i) {
        const float *c = coefs + (size_t)i * 7;
        i2d_unet_eps(prog, n_ops, wts, arena, in_off, out_off, H, Hp, nb, films + (size_t)i * F, x, eps);
        for (int j = 0; j < n; ++j) {
            float a = (x[j] + (-c[0]) * eps[j]) * c[1];
            a = a < -x0_clip ? -x0_clip : (a > x0_clip ? x0_clip : a);
            x0[j] = a;
            float e = (x[j] + (-c[2]) * a) * c[3];
            if (eps_clip > 0) e = e < -eps_clip ? -eps_clip : (e > eps_clip ? eps_clip : e);
            float m = a * c[4] + c[5] * e;
            if (noise) m = m + c[6] * noise[(size_t)i * n + j];
            x[j] = m;
        }
    }
    if (final_clip > 0)
        for (int j = 0; j < n; ++j) x[j] = x[j] < -final_clip ? -final_clip : (x[j] > final_clip ? final_clip : x[j]);
}
'''


# ------------------------------------------------------------------------------ build and load
def cpu_has_avx2_fma() -> bool:
    """True where the CPU has AVX2 and FMA (Linux /proc/cpuinfo; else torch's kernel choice)."""
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('flags'):
                flags = set(line.split(':', 1)[1].split())
                return {'avx2', 'fma'} <= flags
    except OSError:
        pass
    return torch.backends.cpu.get_cpu_capability() in ('AVX2', 'AVX512')


def compile_flags() -> list[str]:
    flags = ['-O3', '-std=gnu99', '-ffp-contract=fast', '-fPIC', '-shared', '-fno-math-errno']
    if cpu_has_avx2_fma():
        flags += ['-mavx2', '-mfma']
    return flags


def cache_dir() -> Path:
    """Where the built library is kept (the first writable of the documented places)."""
    candidates = []
    if os.environ.get('I2D_NATIVE_CACHE'):
        candidates.append(Path(os.environ['I2D_NATIVE_CACHE']))
    xdg = os.environ.get('XDG_CACHE_HOME')
    candidates.append(Path(xdg) / 'i2d_policy' if xdg else Path.home() / '.cache' / 'i2d_policy')
    candidates.append(Path(tempfile.gettempdir()) / f'i2d_policy-{os.getuid()}')
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            continue
    raise NativeUnavailable('no writable cache directory for the native kernel')


_LIB: ctypes.CDLL | None = None
_LIB_ERROR: str | None = None
_LIB_LOCK = threading.Lock()
LIB_INFO: dict[str, str] = {}
"""After :func:`load_library`: 'path', 'flags' (what the kernel was built with), 'simd'."""


def load_library() -> ctypes.CDLL:
    """Build (once, cached) and load the kernel; :class:`NativeUnavailable` saying why not."""
    global _LIB, _LIB_ERROR
    with _LIB_LOCK:
        if _LIB is not None:
            return _LIB
        if _LIB_ERROR is not None:
            raise NativeUnavailable(_LIB_ERROR)
        try:
            _LIB = _build_and_load()
        except NativeUnavailable as exc:
            _LIB_ERROR = str(exc)
            raise
        return _LIB


def _build_and_load() -> ctypes.CDLL:
    cc = os.environ.get('CC') or shutil.which('cc') or shutil.which('gcc')
    if not cc or not shutil.which(cc.split()[0]):
        raise NativeUnavailable('no C compiler (cc / gcc / $CC) to build the native kernel')
    flags = compile_flags()
    key = hashlib.sha256('\0'.join([C_SOURCE, cc] + flags).encode()).hexdigest()[:16]
    d = cache_dir()
    so = d / f'native_unet-{key}.so'
    if not so.is_file():
        fd, tmp_so = tempfile.mkstemp(prefix='.native_unet-', suffix='.so', dir=d)
        os.close(fd)
        src = Path(tmp_so).with_suffix('.c')
        try:
            src.write_text(C_SOURCE)
            res = subprocess.run(cc.split() + flags + ['-o', tmp_so, str(src), '-lm'],
                                 capture_output=True, text=True, timeout=120)
            if res.returncode != 0:
                raise NativeUnavailable(f'building the native kernel failed ({cc}): {res.stderr.strip()[-500:]}')
            os.replace(tmp_so, so)  # atomic: concurrent builders each write their own temp file
        except (OSError, subprocess.SubprocessError) as exc:
            raise NativeUnavailable(f'building the native kernel failed: {exc}') from exc
        finally:
            for p in (Path(tmp_so), src):
                p.unlink(missing_ok=True)
    try:
        lib = ctypes.CDLL(str(so))
    except OSError as exc:
        raise NativeUnavailable(f'loading the native kernel {so} failed: {exc}') from exc
    p, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    lib.i2d_unet_eps.argtypes = [p, i, p, p, i, i, i, i, i, p, p, p]
    lib.i2d_unet_eps.restype = None
    lib.i2d_ddim_sample.argtypes = [p, i, p, p, i, i, i, i, i, i, i, p, p, p, f, f, f, p]
    lib.i2d_ddim_sample.restype = None
    LIB_INFO.update(path=str(so), flags=' '.join(flags),
                    simd='AVX2+FMA' if '-mavx2' in flags else 'scalar (no AVX2/FMA)')
    return lib


# ------------------------------------------------------------------------------ the program
class NativeUNet:
    """A :class:`UNet1D`'s ``forward_with_film`` as a native program (weights copied, batch 1)."""

    def __init__(self, unet: UNet1D) -> None:
        if not isinstance(unet, UNet1D):
            raise NativeUnavailable(f'not a UNet1D: {type(unet).__name__}')
        self.lib = load_library()
        self.cfg = cfg = unet.cfg
        self._weights: list[np.ndarray] = []
        self._w_size = 0
        self._arena_size = 0
        self._ops: list[list[int]] = []
        film_off, off = {}, 0
        for b in unet.res_blocks:
            film_off[id(b)] = (off, off + b.out_channels)
            off += 2 * b.out_channels
        self.film_dim = off
        self.horizon, self.n_bins, self.padded = cfg.horizon, cfg.n_bins, cfg.padded_horizon
        with torch.no_grad():
            self.in_off = self._buf(self.padded * self.n_bins)
            h, c, length = self.in_off, self.n_bins, self.padded
            skips = []
            for level in unet.downs:
                for block in level.blocks:
                    h, c, length = self._res(block, h, c, length, film_off)
                skips.append((h, c, length))
                h, c, length = self._resample(level.resample, h, c, length)
            for block in unet.mid.blocks:
                h, c, length = self._res(block, h, c, length, film_off)
            for level in unet.ups:
                s, cs, ls = skips.pop()
                if ls != length:
                    raise NativeUnavailable(f'skip length {ls} != {length}')
                out = self._buf(length * (c + cs))
                self._ops.append([OP_CAT, h, s, out, length, c, cs])
                h, c = out, c + cs
                for block in level.blocks:
                    h, c, length = self._res(block, h, c, length, film_off)
                h, c, length = self._resample(level.resample, h, c, length)
            if not (isinstance(unet.final, nn.Sequential) and len(unet.final) == 2):
                raise NativeUnavailable('unexpected final layers')
            h, c, length = self._block(unet.final[0], h, c, length, None)
            h, c, length = self._conv(unet.final[1], h, c, length)
        if (c, length) != (self.n_bins, self.padded):
            raise NativeUnavailable(f'output ({c}, {length}) != ({self.n_bins}, {self.padded})')
        self.out_off = h
        prog = np.full((len(self._ops), REC), -1, dtype=np.int32)
        for i, op in enumerate(self._ops):
            prog[i, :len(op)] = op
        self.prog = torch.from_numpy(prog)
        self.weights = torch.from_numpy(np.concatenate(self._weights).astype(np.float32))
        self.arena = torch.zeros(self._arena_size, dtype=torch.float32)
        self.n_ops = len(self._ops)
        del self._weights

    # ---- builders (each returns (offset, channels, length) of its output)
    def _buf(self, n: int) -> int:
        off = self._arena_size
        self._arena_size += n
        return off

    def _w(self, t: torch.Tensor | None) -> int:
        if t is None:
            return -1
        a = t.detach().to('cpu', torch.float32).contiguous().numpy().ravel()
        off = self._w_size
        self._weights.append(a)
        self._w_size += a.size
        return off

    def _conv(self, m: nn.Module, h: int, c: int, length: int) -> tuple[int, int, int]:
        if type(m) not in (nn.Conv1d, nn.ConvTranspose1d) or m.groups != 1 or m.dilation != (1,) \
                or m.padding_mode != 'zeros' or isinstance(m.padding, str) or m.in_channels != c:
            raise NativeUnavailable(f'unsupported layer {m}')
        k, s, p = m.kernel_size[0], m.stride[0], m.padding[0]
        if max(m.in_channels, m.out_channels) > MAX_CHANNELS:
            raise NativeUnavailable(f'more than {MAX_CHANNELS} channels')
        if type(m) is nn.Conv1d:
            lo = (length + 2 * p - k) // s + 1
            w = m.weight.permute(2, 1, 0)   # (C_out, C_in, K) -> (K, C_in, C_out)
            op = OP_CONV
        else:
            if m.output_padding != (0,):
                raise NativeUnavailable(f'unsupported layer {m}')
            lo = (length - 1) * s - 2 * p + k
            w = m.weight.permute(2, 0, 1)   # (C_in, C_out, K) -> (K, C_in, C_out)
            op = OP_CONVT
        if lo < 1:
            raise NativeUnavailable(f'{m}: no output positions')
        out = self._buf(lo * m.out_channels)
        self._ops.append([op, h, -1, out, length, c, m.out_channels, k, s, p, self._w(w), self._w(m.bias)])
        return out, m.out_channels, lo

    def _block(self, blk: nn.Module, h: int, c: int, length: int, film) -> tuple[int, int, int]:
        if type(blk) is not Conv1dBlock or type(blk.norm) is not nn.GroupNorm or not blk.norm.affine:
            raise NativeUnavailable(f'unsupported block {blk}')
        h, c, length = self._conv(blk.conv, h, c, length)
        eps_bits = struct.unpack('i', struct.pack('f', float(blk.norm.eps)))[0]
        scale, shift = film if film is not None else (-1, -1)
        self._ops.append([OP_GN_MISH, h, -1, h, length, c, blk.norm.num_groups, 0, eps_bits, 0,
                          self._w(blk.norm.weight), self._w(blk.norm.bias), scale, shift])
        return h, c, length

    def _res(self, block: nn.Module, h: int, c: int, length: int, film_off) -> tuple[int, int, int]:
        if type(block) is not ResidualBlock:
            raise NativeUnavailable(f'unsupported block {type(block).__name__}')
        a, ca, la = self._block(block.block1, h, c, length, film_off[id(block)])
        b, cb, lb = self._block(block.block2, a, ca, la, None)
        if isinstance(block.skip, nn.Identity):
            skip, cs, ls = h, c, length
        else:
            skip, cs, ls = self._conv(block.skip, h, c, length)
        if (cs, ls) != (cb, lb):
            raise NativeUnavailable('skip shape differs')
        out = self._buf(lb * cb)
        self._ops.append([OP_ADD, b, skip, out, lb * cb])
        return out, cb, lb

    def _resample(self, m: nn.Module, h: int, c: int, length: int) -> tuple[int, int, int]:
        if isinstance(m, nn.Identity):
            return h, c, length
        return self._conv(m, h, c, length)

    # ---- calls
    def eps(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (1, H, n_bins), film (1, F) (from ``UNet1D.film``) -> eps (1, H, n_bins)."""
        x = x.detach().to(torch.float32).contiguous()
        film = film.detach().to(torch.float32).contiguous()
        if x.shape != (1, self.horizon, self.n_bins) or film.shape != (1, self.film_dim):
            raise ValueError(f'batch 1 only: x {tuple(x.shape)}, film {tuple(film.shape)}')
        out = torch.empty_like(x)
        self.lib.i2d_unet_eps(self.prog.data_ptr(), self.n_ops, self.weights.data_ptr(), self.arena.data_ptr(),
                              self.in_off, self.out_off, self.horizon, self.padded, self.n_bins,
                              film.data_ptr(), x.data_ptr(), out.data_ptr())
        return out


class NativeDDIM:
    """:meth:`DDIMSampler.sample` for batch 1 and no chain (``x0`` only), one native call per plan.

    ``sample(state (1, cond_dim), x (1, H, n_bins) initial noise, noise (K, 1, H, n_bins) or None)``
    -> x0 (1, H, n_bins); the caller draws x and the noise exactly as the sampler does.
    """

    def __init__(self, unet: UNet1D, sampler: DDIMSampler, eta: float) -> None:
        self.net = NativeUNet(unet)
        self.sampler, self.eta = sampler, float(eta)
        k = sampler.n_steps
        f = sampler.coefs(self.eta).floats
        names = ('sqrt_1m_ab', 'inv_sqrt_ab', 'sqrt_ab', 'inv_sqrt_1m_ab', 'sqrt_ab_prev', 'dir_coef', 'std')
        self.coefs = torch.tensor([[f[n][i] for n in names] for i in range(k)], dtype=torch.float32)
        cfg = sampler.cfg
        self.clips = (float(cfg.x0_clip), float(cfg.eps_clip), float(cfg.final_clip))
        # FiLM split: film_params(emb) of block j is Linear_j(mish(cat(temb, cond))) with
        # temb = step_mlp(sin(t)); mish acts per element, so the linear is W_t mish(temb) (a
        # constant per step, precomputed) + W_c mish(cond) + bias (one product per plan).
        with torch.no_grad():
            e = unet.cfg.step_embed_dim
            ws, bs, plus = [], [], []
            for b in unet.res_blocks:
                act, lin = b.film[0], b.film[1]
                if not (isinstance(act, nn.Mish) and isinstance(lin, nn.Linear)):
                    raise NativeUnavailable('unexpected FiLM layers')
                ws.append(lin.weight.detach().float())
                bs.append(lin.bias.detach().float())
                plus.append(torch.cat([torch.ones(b.out_channels), torch.zeros(b.out_channels)]))
            w = torch.cat(ws)                               # (F, E + cond_dim)
            temb = unet.step_mlp(sinusoidal_embedding(sampler.timesteps.cpu(), e))  # (K, E)
            self._film_t = (F.mish(temb) @ w[:, :e].T).contiguous()            # (K, F)
            self._w_cond = w[:, e:].contiguous()                               # (F, cond_dim)
            self._film_b = torch.cat(bs) + torch.cat(plus)                     # (F,) bias, +1 on the scales
        if self._film_t.shape[1] != self.net.film_dim:
            raise NativeUnavailable('FiLM size differs')

    def films(self, state: torch.Tensor) -> torch.Tensor:
        """(1, cond_dim) -> the FiLM rows of all K steps, (K, F)."""
        with torch.no_grad():
            c = torch.addmv(self._film_b, self._w_cond, F.mish(state.detach().to('cpu', torch.float32)[0]))
            return (self._film_t + c).contiguous()

    def sample(self, state: torch.Tensor, x: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        k, n = self.sampler.n_steps, self.net
        films = self.films(state)
        x = x.detach().to('cpu', torch.float32).contiguous().clone()
        if x.shape != (1, n.horizon, n.n_bins):
            raise ValueError(f'batch 1 only: x {tuple(x.shape)}')
        if n.horizon * n.n_bins > MAX_PLAN:
            raise NativeUnavailable('plan too large')
        if self.eta > 0:
            if noise is None:
                raise ValueError('eta > 0 needs the noise')
            noise = noise.detach().to('cpu', torch.float32).contiguous()
            noise_ptr = noise.data_ptr()
        else:
            noise_ptr = None
        n.lib.i2d_ddim_sample(n.prog.data_ptr(), n.n_ops, n.weights.data_ptr(), n.arena.data_ptr(),
                              n.in_off, n.out_off, n.horizon, n.padded, n.n_bins, k, n.film_dim,
                              films.data_ptr(), self.coefs.data_ptr(), noise_ptr, *self.clips, x.data_ptr())
        return x
