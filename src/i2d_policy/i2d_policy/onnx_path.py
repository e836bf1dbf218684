"""fast_path 'onnx': the DPA's inference graphs exported to ONNX and run by onnxruntime.

At batch 1 the plan is per-op overhead bound in torch (``docs/benchmarks/dpa_latency.md``): a
U-Net step is ~85 small ops and K = 50 steps are ~4 000 op dispatches per plan even in one frozen
TorchScript graph (``unrolled``). onnxruntime runs a prepared graph with a much smaller cost per
node. Three graphs, each built once at start, in memory (no files), and run by an
``onnxruntime.InferenceSession`` (sequential executor, ``intra_op_num_threads`` = the node's
threads, all graph optimisations on, no spinning worker threads):

- **the sampler** (:class:`OnnxDDIM`): the whole K-step DDIM loop over the U-Net as ONE graph,
  ``(state (1, cond_dim), x (1, H, n_bins) initial noise[, noise (K, H, n_bins) per-step noise])
  -> x0 (1, H, n_bins)``: the FiLM of all K steps from the state, then K copies of one exported
  DDIM step (U-Net + the update of :meth:`DDIMSampler._mean_fast` + the noise), the weights shared
  by all copies, then the final clip. The caller draws x and the noise from the plan's generator
  exactly as :meth:`DDIMSampler.sample` does, so plans stay reproducible and equal to the torch
  sampler's to float rounding. Exporting the 50-step loop from one trace takes ~20 s on a busy
  2-core machine; exporting one step (with its coefficients as scalar inputs) and joining K
  copies of it with the ``onnx`` helpers gives the same graph, ~2 s with the session for K = 50.
- **the frame tokens** (:class:`OnnxEncoder`, the per-frame backbone + token projection) and
- **the state head** (transformer + MLP on the P + 1 cached tokens), checked against the eager
  modules at start as the TorchScript ones are.

The torch modules are exported with torch's TorchScript-based exporter (``dynamo=False``; the
``onnx`` package is needed for it); the maths is that of the modules, so only the order of float
operations can differ (the planner checks it against the torch sampler at start). Anything that
cannot run here (onnxruntime or onnx missing, a failed export, a session that does not load)
raises :class:`OnnxUnavailable`, and the planner falls back to the TorchScript paths.
"""
from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any

import numpy as np
import torch
from torch import nn

from .ddim import DDIMSampler

OPSET = 18
COEF_NAMES = ('neg_sqrt_1m_ab', 'inv_sqrt_ab', 'neg_sqrt_ab', 'inv_sqrt_1m_ab', 'sqrt_ab_prev', 'dir_coef', 'std')
"""The per-step scalars of one DDIM step, inputs of the exported step graph (constants of the
joined loop): the Python floats :meth:`DDIMSampler._mean_fast` uses (the first and third negated)."""


class OnnxUnavailable(RuntimeError):
    """The onnx path cannot run here (onnxruntime / onnx missing, a failed export or session)."""


def import_runtime() -> Any:
    """onnxruntime, after checking that the exporter's ``onnx`` is there too; else OnnxUnavailable."""
    try:
        import onnx  # noqa: F401 - torch's exporter needs it
        import onnxruntime
    except ImportError as exc:
        raise OnnxUnavailable(f'{exc.name or exc} is not installed') from exc
    return onnxruntime


def runtime_version() -> str:
    """'onnxruntime X (onnx Y)', or why it is not there."""
    try:
        import onnx
        ort = import_runtime()
    except OnnxUnavailable as exc:
        return f'onnxruntime unavailable ({exc})'
    return f'onnxruntime {ort.__version__} (onnx {onnx.__version__})'


@contextlib.contextmanager
def _exporting():
    """no_grad, the exporter's and tracer's warnings silenced, and torch's fused transformer
    encoder layer off (``_transformer_encoder_layer_fwd`` has no ONNX form; the same maths)."""
    was = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter('ignore')
            yield
    finally:
        torch.backends.mha.set_fastpath_enabled(was)


def export(module: nn.Module, args: tuple, input_names: list[str], output_names: list[str]) -> bytes:
    """``module`` (eval mode) traced with ``args`` -> ONNX model bytes (fixed shapes, weights inside)."""
    import_runtime()
    buf = io.BytesIO()
    try:
        with _exporting():
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET, input_names=input_names,
                              output_names=output_names, do_constant_folding=True)
    except Exception as exc:  # noqa: BLE001 - the caller falls back to torch
        raise OnnxUnavailable(f'export of {type(module).__name__} failed ({type(exc).__name__}: {exc})') from exc
    return buf.getvalue()


def session(model: bytes, threads: int = 1) -> Any:
    """An InferenceSession on the CPU: ``threads`` intra-op threads, sequential, all optimisations."""
    ort = import_runtime()
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry('session.intra_op.allow_spinning', '0')  # shared cores: no busy wait
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(model, so, providers=['CPUExecutionProvider'])
    except Exception as exc:  # noqa: BLE001
        raise OnnxUnavailable(f'onnxruntime could not load the graph ({type(exc).__name__}: {exc})') from exc


# ------------------------------------------------------------------------------ the sampler
class _Film(nn.Module):
    """state (1, cond_dim) -> the FiLM rows of all K steps (K, F) (``UNet1D.film``)."""

    def __init__(self, unet: nn.Module, timesteps: torch.Tensor) -> None:
        super().__init__()
        self.unet = unet
        self.register_buffer('timesteps', timesteps.detach().cpu().clone())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.unet.film(self.timesteps, state.repeat(self.timesteps.shape[0], 1))


class _Step(nn.Module):
    """One DDIM step: x (1, H, n), film (1, F)[, noise (1, H, n)], the step's scalars -> x_next.

    The update is :meth:`DDIMSampler._mean_fast` (then ``+ std * noise`` for eta > 0) with the
    step's coefficients as inputs, so one export serves every step of the loop."""

    def __init__(self, unet: nn.Module, sampler: DDIMSampler, stochastic: bool) -> None:
        super().__init__()
        self.unet, self.stochastic = unet, stochastic
        cfg = sampler.cfg
        self.x0_clip, self.eps_clip = float(cfg.x0_clip), float(cfg.eps_clip)

    def forward(self, x, film, *rest):
        if self.stochastic:
            noise, a, b, c, d, e, f, g = rest
        else:
            a, b, c, d, e, f, g = rest
        eps = self.unet.forward_with_film(x, film)
        x0 = ((x + eps * a) * b).clamp(-self.x0_clip, self.x0_clip)
        eps = (x + x0 * c) * d
        if self.eps_clip > 0:
            eps = eps.clamp(-self.eps_clip, self.eps_clip)
        mean = x0 * e + eps * f
        return mean + noise * g if self.stochastic else mean


def _step_coefs(sampler: DDIMSampler, eta: float) -> list[list[float]]:
    """(K, 7) the scalars of :data:`COEF_NAMES` per step, from the sampler's Python floats."""
    f = sampler.coefs(eta).floats
    return [[-f['sqrt_1m_ab'][i], f['inv_sqrt_ab'][i], -f['sqrt_ab'][i], f['inv_sqrt_1m_ab'][i],
             f['sqrt_ab_prev'][i], f['dir_coef'][i], f['std'][i]] for i in range(sampler.n_steps)]


def join_loop(film_model: bytes, step_model: bytes, coefs: list[list[float]], stochastic: bool,
              final_clip: float, shapes: dict[str, tuple[int, ...]]) -> bytes:
    """The K-step loop as one ONNX graph from the FiLM graph and one step graph.

    Graph inputs ``state``, ``x`` (and ``noise`` (K, H, n) when ``stochastic``), output ``x0``.
    The step graph's initializers (the U-Net's weights) appear once and every copy reads them;
    its other tensors are renamed per step; its scalar inputs become per-step constants."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    film_g = onnx.load_from_string(film_model).graph
    step_m = onnx.load_from_string(step_model)
    step_g = step_m.graph
    k = len(coefs)
    nodes, inits = [], []

    def renamed(graph, prefix: str, mapping: dict[str, str], init_prefix: str = '') -> list:
        """graph's nodes with every tensor name prefixed (``mapping`` first; initializers get
        ``init_prefix``)."""
        init_names = {t.name for t in graph.initializer}
        out = []
        for node in graph.node:
            n = onnx.NodeProto()
            n.CopyFrom(node)
            if any(a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS) for a in n.attribute):
                raise OnnxUnavailable(f'{node.op_type} with a subgraph in the exported step')
            n.name = prefix + node.name
            for io_list in (n.input, n.output):
                for j, name in enumerate(io_list):
                    if name in init_names:
                        io_list[j] = init_prefix + name
                    elif name:
                        io_list[j] = mapping.get(name, prefix + name)
            out.append(n)
        return out

    # FiLM of all K steps, split into one (1, F) row per step
    for t in film_g.initializer:
        t2 = onnx.TensorProto()
        t2.CopyFrom(t)
        t2.name = 'film/' + t.name
        inits.append(t2)
    nodes.extend(renamed(film_g, 'film/', {film_g.input[0].name: 'state', film_g.output[0].name: 'films'},
                         init_prefix='film/'))
    ones = numpy_helper.from_array(np.ones(k, np.int64), 'split_ones')
    inits.append(ones)
    nodes.append(helper.make_node('Split', ['films', 'split_ones'], [f'film_{i}' for i in range(k)], axis=0,
                                  name='split_films'))
    if stochastic:
        nodes.append(helper.make_node('Split', ['noise', 'split_ones'], [f'noise_{i}' for i in range(k)], axis=0,
                                      name='split_noise'))
    inits.extend(step_g.initializer)   # the U-Net's weights, shared by every step
    in_names = [i.name for i in step_g.input]   # the exporter drops unused inputs ('std' at eta 0)
    if in_names[:2] != ['x', 'film'] or len(step_g.output) != 1 or \
            any(n not in COEF_NAMES and n != 'noise' for n in in_names[2:]) or stochastic != ('noise' in in_names):
        raise OnnxUnavailable(f'the exported step has inputs {in_names}, {len(step_g.output)} output(s)')
    coef_in = [n for n in in_names[2:] if n != 'noise']
    prev = 'x'
    for i in range(k):
        mapping = {'x': prev, 'film': f'film_{i}', 'noise': f'noise_{i}', step_g.output[0].name: f'x_{i + 1}'}
        for name in coef_in:
            mapping[name] = f'c{i}/{name}'
            value = coefs[i][COEF_NAMES.index(name)]
            inits.append(numpy_helper.from_array(np.array(value, np.float32), f'c{i}/{name}'))
        nodes.extend(renamed(step_g, f's{i}/', mapping))
        prev = f'x_{i + 1}'
    if final_clip > 0:
        inits += [numpy_helper.from_array(np.array(-final_clip, np.float32), 'final_lo'),
                  numpy_helper.from_array(np.array(final_clip, np.float32), 'final_hi')]
        nodes.append(helper.make_node('Clip', [prev, 'final_lo', 'final_hi'], ['x0'], name='final_clip'))
    else:
        nodes.append(helper.make_node('Identity', [prev], ['x0'], name='final'))
    inputs = [helper.make_tensor_value_info('state', TensorProto.FLOAT, shapes['state']),
              helper.make_tensor_value_info('x', TensorProto.FLOAT, shapes['x'])]
    if stochastic:
        inputs.append(helper.make_tensor_value_info('noise', TensorProto.FLOAT, shapes['noise']))
    graph = helper.make_graph(nodes, 'dpa_ddim_loop', inputs,
                              [helper.make_tensor_value_info('x0', TensorProto.FLOAT, shapes['x'])], inits)
    model = helper.make_model(graph, opset_imports=list(step_m.opset_import), producer_name='i2d_policy.onnx_path')
    model.ir_version = step_m.ir_version
    return model.SerializeToString()


class OnnxDDIM:
    """:meth:`DDIMSampler.sample` for batch 1 and no chain (``x0`` only), one onnxruntime run per plan.

    ``sample(state (1, cond_dim), x (1, H, n_bins) initial noise, noise (K, 1, H, n_bins) or None)``
    -> x0 (1, H, n_bins); the caller draws x and the noise exactly as the sampler does. The
    weights are baked in: rebuild after a parameter update."""

    def __init__(self, unet: nn.Module, sampler: DDIMSampler, eta: float, threads: int = 1) -> None:
        import_runtime()
        self.eta = float(eta)
        self.stochastic = self.eta > 0
        cfg = unet.cfg
        k = sampler.n_steps
        self.k, self.horizon, self.n_bins = k, cfg.horizon, cfg.n_bins
        was_training = unet.training
        unet.eval()
        try:
            state = torch.zeros(1, cfg.cond_dim)
            film_mod = _Film(unet, sampler.timesteps).eval()
            film_bytes = export(film_mod, (state,), ['state'], ['films'])
            with torch.no_grad():
                film = film_mod(state)[:1]
            x = torch.zeros(1, cfg.horizon, cfg.n_bins)
            scal = tuple(torch.tensor(0.5) for _ in COEF_NAMES)
            step_args = (x, film) + ((torch.zeros_like(x),) if self.stochastic else ()) + scal
            names = ['x', 'film'] + (['noise'] if self.stochastic else []) + list(COEF_NAMES)
            step_bytes = export(_Step(unet, sampler, self.stochastic).eval(), step_args, names, ['x_next'])
        finally:
            unet.train(was_training)
        shapes = {'state': (1, cfg.cond_dim), 'x': (1, cfg.horizon, cfg.n_bins), 'noise': (k, cfg.horizon, cfg.n_bins)}
        self.model = join_loop(film_bytes, step_bytes, _step_coefs(sampler, self.eta), self.stochastic,
                               float(sampler.cfg.final_clip), shapes)
        self.session = session(self.model, threads)

    def sample(self, state: torch.Tensor, x: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        feeds = {'state': state.detach().to('cpu', torch.float32).numpy().reshape(1, -1),
                 'x': x.detach().to('cpu', torch.float32).numpy()}
        if feeds['x'].shape != (1, self.horizon, self.n_bins):
            raise ValueError(f'batch 1 only: x {feeds["x"].shape}')
        if self.stochastic:
            if noise is None:
                raise ValueError('eta > 0 needs the noise')
            feeds['noise'] = noise.detach().to('cpu', torch.float32).numpy().reshape(self.k, self.horizon, self.n_bins)
        return torch.from_numpy(self.session.run(None, feeds)[0])


# ------------------------------------------------------------------------------ the encoder
class OnnxEncoder:
    """The two halves of a :class:`~i2d_policy.state_encoder.StateEncoder` as onnxruntime sessions.

    Offers what :class:`~i2d_policy.state_encoder.FrameContext` uses (``cfg``, ``parameters``,
    ``encode_frames``, ``forward_tokens``), like the planner's ``TracedEncoder``. Each call runs
    with ``torch.get_num_threads()`` intra-op threads (the planner sets the encoder's threads
    around it), one session per thread count, made at its first use. Weights are baked in.

    ``tokens_module`` / ``state_module``: the modules to export (frames (1, 1, 3, H, W) uint8 ->
    (1, 1, d_model); tokens (1, P+1, d_model) -> (1, state_dim)).
    """

    def __init__(self, encoder: nn.Module, tokens_module: nn.Module, state_module: nn.Module) -> None:
        import_runtime()
        self.encoder = encoder
        self.cfg = encoder.cfg
        h, w = encoder.cfg.image_size
        gen = torch.Generator().manual_seed(0)
        self.check_frame = torch.randint(0, 256, (1, 1, 3, h, w), dtype=torch.uint8, generator=gen)
        self.check_tokens = torch.randn(1, encoder.cfg.n_frames, encoder.cfg.d_model, generator=gen)
        self._models = (export(tokens_module.eval(), (self.check_frame,), ['frames'], ['tokens']),
                        export(state_module.eval(), (self.check_tokens,), ['tokens'], ['state']))
        self._sessions: dict[int, tuple[Any, Any]] = {}
        self._sessions_for(torch.get_num_threads())

    def _sessions_for(self, threads: int) -> tuple[Any, Any]:
        if threads not in self._sessions:
            self._sessions[threads] = (session(self._models[0], threads), session(self._models[1], threads))
        return self._sessions[threads]

    def parameters(self):
        return self.encoder.parameters()

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.shape[:2] != (1, 1):
            raise ValueError(f'one frame of one stream only: {tuple(frames.shape)}')
        tok = self._sessions_for(torch.get_num_threads())[0]
        return torch.from_numpy(tok.run(None, {'frames': frames.detach().cpu().contiguous().numpy()})[0])

    def forward_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        head = self._sessions_for(torch.get_num_threads())[1]
        return torch.from_numpy(head.run(None, {'tokens': tokens.detach().to('cpu', torch.float32).numpy()})[0])

    def max_error(self) -> float:
        """Largest |onnx - eager| over a random frame and random tokens."""
        with torch.inference_mode():
            a = (self.encode_frames(self.check_frame) - self.encoder.encode_frames(self.check_frame)).abs().max()
            b = (self.forward_tokens(self.check_tokens) - self.encoder.forward_tokens(self.check_tokens)).abs().max()
        return float(max(a, b))
