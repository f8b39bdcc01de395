"""Native CPU kernels of the subgraph layer: its forward in one pass, its LayerNorm -> ReLU -> max-pool backward in one.

Done with torch ops, a layer's LayerNorm, ReLU and max-pool are about a dozen passes over the ``[V, 64]`` node
features (the normalisation and its backward, the ReLU and its mask, the scatter max-pool, the gathers and the
comparison that route the pooled gradient back): memory-bound work that took more time than the layer's GEMMs.
``subgraph.c`` computes the forward's GEMM a few rows at a time and normalises, activates and pools those rows
while they are in registers, so the pre-activations never go to memory; the backward is one pass over the rows.
Both run over polylines on torch's intra-op threads; the backward's GEMMs stay torch's. For inference,
:func:`subgraph_forward` takes each polyline through every layer in one call, with no ``[V, D]`` buffer at all.

The C file is compiled on first use with the system's C compiler (``$CC``, else ``cc``) for this CPU and OpenMP,
and cached under ``$VECTORNET_CACHE_DIR`` (default ``~/.cache/vectornet``), keyed by the source, the compiler,
its flags and the CPU's features; it takes about a second. Without a compiler, off Linux, or with
``VECTORNET_KERNELS=0``, :func:`available` is False and the model runs the same layers with torch ops (one
warning says why). The results agree with the torch ops to float32 rounding (``tests/kernels``).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Final

import torch

from vectornet.cpu import cpu_features

SOURCE: Final = Path(__file__).with_name("subgraph.c")
# -ffp-contract=off: the backward recomputes the forward's activations and compares them bit for bit with the
# pooled maxima (subgraph.c); -fno-math-errno lets sqrtf be one instruction.
_FLAGS: Final = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-fopenmp", "-shared", "-fPIC")
_NATIVE_ARCH: Final = {"x86_64": "-march=native", "AMD64": "-march=native", "aarch64": "-mcpu=native"}
ENV_SWITCH: Final = "VECTORNET_KERNELS"
ENV_CACHE: Final = "VECTORNET_CACHE_DIR"

_enabled = True


class _Library(ctypes.CDLL):
    max_features: int


def _cache_dir() -> Path:
    if os.environ.get(ENV_CACHE):
        return Path(os.environ[ENV_CACHE])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vectornet"


def _build(compiler: str, flags: list[str], target: Path) -> None:
    """Compile :data:`SOURCE` into ``target`` atomically.

    Concurrent processes (DDP ranks) each build their own temporary file and rename it, so none loads a
    half-written library.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=target.stem, suffix=".so.tmp", dir=target.parent)
    os.close(handle)
    try:
        subprocess.run([compiler, *flags, "-o", temporary, str(SOURCE), "-lm"], check=True, capture_output=True,
                       text=True, timeout=300)
        os.replace(temporary, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)


def _load() -> _Library:
    """Build (if not cached) and load the library; raises OSError or CalledProcessError with the reason."""
    if not sys.platform.startswith("linux"):
        raise OSError(f"native kernels are built on Linux only (this is {sys.platform})")
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise OSError("no C compiler (set $CC, or install gcc)")
    flags = [*_FLAGS, *filter(None, [_NATIVE_ARCH.get(platform.machine())])]
    version = subprocess.run([compiler, "--version"], check=True, capture_output=True, text=True).stdout
    key = hashlib.sha256("\n".join([SOURCE.read_text(), compiler, version, *flags, cpu_features()]).encode())
    target = _cache_dir() / f"subgraph-{key.hexdigest()[:20]}.so"
    if not target.exists():
        _build(compiler, flags, target)
    # torch is imported, so its OpenMP runtime is loaded: the library's libgomp resolves to that one, and the
    # kernels run on the same thread pool as torch's ops.
    library = ctypes.CDLL(str(target))
    pointer, size = ctypes.c_void_p, ctypes.c_int64
    library.vn_layer_forward.argtypes = [size, size, size, size, pointer, pointer, pointer, pointer, size, pointer,
                                         pointer, ctypes.c_float, *[pointer] * 4, ctypes.c_int]
    library.vn_layer_forward.restype = None
    library.vn_norm_relu_pool_backward.argtypes = [size, size, *[pointer] * 11, ctypes.c_int]
    library.vn_norm_relu_pool_backward.restype = None
    library.vn_subgraph_forward.argtypes = [size] * 5 + [pointer] * 8 + [ctypes.c_int]
    library.vn_subgraph_forward.restype = ctypes.c_int
    library.vn_polyline_offsets.argtypes = [size, size, pointer, pointer]
    library.vn_polyline_offsets.restype = ctypes.c_int
    library.vn_max_features.restype = ctypes.c_int
    loaded: _Library = library  # type: ignore[assignment]
    loaded.max_features = library.vn_max_features()
    return loaded


@functools.cache
def _library() -> _Library | None:
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return None
    try:
        return _load()
    except (OSError, subprocess.SubprocessError) as error:
        detail = error.stderr.strip() if isinstance(error, subprocess.CalledProcessError) and error.stderr else ""
        warnings.warn(f"vectornet: native CPU kernels unavailable, using torch ops (slower): {error} {detail}",
                      RuntimeWarning, stacklevel=3)
        return None


def available(features: int = 64) -> bool:
    """Whether the native kernels are loaded (and not switched off by :func:`disabled`) for rows of ``features``.

    They take at most 1,024 features.
    """
    library = _library() if _enabled else None
    return library is not None and 0 < features <= library.max_features


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Run the block with torch ops only (to compare the two, or to time them side by side)."""
    global _enabled
    before, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = before


def _loaded() -> _Library:
    library = _library()
    assert library is not None, "native kernels are not available"
    return library


def _pointer(tensor: torch.Tensor | None) -> int | None:
    return None if tensor is None else tensor.data_ptr()


def _threads(rows: int) -> int:
    # A second thread pays from a few hundred rows on (a batch-1 scene has about 800); the thread count itself is
    # torch's, which vectornet.cpu.threads_for sets per batch and load.
    return 1 if rows < 512 else torch.get_num_threads()


def _checked(*tensors: torch.Tensor) -> None:
    for tensor in tensors:
        if tensor.dtype != torch.float32 or tensor.device.type != "cpu" or not tensor.is_contiguous():
            raise ValueError(f"native kernels take contiguous float32 CPU tensors, got {tensor.dtype} on "
                             f"{tensor.device} (contiguous: {tensor.is_contiguous()})")


def _checked_offsets(offsets: torch.Tensor, rows: int) -> None:
    if offsets.dtype != torch.int64 or offsets.device.type != "cpu" or not offsets.is_contiguous():
        raise ValueError(f"offsets must be a contiguous int64 CPU tensor, got {offsets.dtype} on {offsets.device}")
    if offsets.dim() != 1 or offsets.shape[0] < 1 or int(offsets[-1]) != rows:
        raise ValueError(f"offsets must be [P + 1] and end at the {rows} rows, got shape {list(offsets.shape)}")


def polyline_offsets(vector_polyline: torch.Tensor, num_polylines: int) -> torch.Tensor | None:
    """``[num_polylines + 1]`` row offsets, polyline ``p`` owning rows ``offsets[p]:offsets[p + 1]``.

    None unless ``vector_polyline`` (each row's polyline, int64) is non-decreasing, so that each polyline's rows
    are one run.

    Raises:
        ValueError: where a row's polyline is outside ``0 .. num_polylines - 1``.
    """
    library = _loaded()
    if vector_polyline.dtype != torch.int64 or vector_polyline.device.type != "cpu" or vector_polyline.dim() != 1:
        raise ValueError(f"vector_polyline must be a 1-D int64 CPU tensor, got {vector_polyline.dtype} "
                         f"{list(vector_polyline.shape)} on {vector_polyline.device}")
    vector_polyline = vector_polyline.contiguous()
    offsets = vector_polyline.new_empty(num_polylines + 1)
    status = library.vn_polyline_offsets(vector_polyline.shape[0], num_polylines, vector_polyline.data_ptr(),
                                         offsets.data_ptr())
    if status == 2:
        raise ValueError(f"a vector's polyline index is outside 0 .. {num_polylines - 1}")
    return None if status else offsets


def layer_forward(
    h: torch.Tensor, weight: torch.Tensor, base: torch.Tensor, offsets: torch.Tensor, gamma: torch.Tensor,
    beta: torch.Tensor, eps: float, nodes: bool, save: bool,
) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None, torch.Tensor]:
    """``(relu(layer_norm(x)), xhat, rstd, pooled)`` of one layer, ``x = h W^T + base[p]`` on polyline ``p``'s rows.

    Polyline ``p`` owns rows ``offsets[p]:offsets[p + 1]`` of the ``[V, K]`` node features ``h``; ``weight`` is
    ``[D, K]`` and ``base`` ``[P, D]`` (a row per polyline) or ``[D]`` (one row for all, a bias). ``pooled`` is
    ``[P, D]``, each polyline's max of the ReLU output (zeros for an empty polyline). The node output is None
    unless ``nodes``; ``xhat`` (``[V, D]``, the normalised rows) and ``rstd`` (``[V]``, the reciprocal standard
    deviations) are None unless ``save``: they are what :func:`norm_relu_pool_backward` takes.
    """
    library = _loaded()
    h = h.contiguous()
    # [K, D]: the GEMM reads one row of it per step of the reduction.
    weight_t = weight.t().contiguous()
    _checked(h, weight_t, base, gamma, beta)
    _checked_offsets(offsets, h.shape[0])
    (rows, width), features = h.shape, weight.shape[0]
    if weight.shape[1] != width:
        raise ValueError(f"weight must be [{features}, {width}] for {width}-wide rows, got {list(weight.shape)}")
    if features > library.max_features:
        raise ValueError(f"native kernels take at most {library.max_features} features, got {features}")
    polylines = offsets.shape[0] - 1
    if base.shape not in ((polylines, features), (features,)):
        raise ValueError(f"base must be [{polylines}, {features}] or [{features}], got {list(base.shape)}")
    out = h.new_empty(rows, features) if nodes else None
    xhat = h.new_empty(rows, features) if save else None
    rstd = h.new_empty(rows) if save else None
    pooled = h.new_empty(polylines, features)
    library.vn_layer_forward(rows, polylines, width, features, offsets.data_ptr(), h.data_ptr(),
                             weight_t.data_ptr(), base.data_ptr(), features if base.dim() == 2 else 0,
                             gamma.data_ptr(), beta.data_ptr(), eps, _pointer(out), _pointer(xhat), _pointer(rstd),
                             pooled.data_ptr(), _threads(rows))
    return out, xhat, rstd, pooled


def norm_relu_pool_backward(
    xhat: torch.Tensor, rstd: torch.Tensor, offsets: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
    pooled: torch.Tensor, grad_out: torch.Tensor | None, grad_pooled: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(grad_z [V, D], grad_z summed per polyline [P, D], grad_gamma [D], grad_beta [D])``.

    The backward of :func:`layer_forward`'s LayerNorm, ReLU and max-pool (``save=True``), given the gradients
    of its node output and/or of ``pooled`` (at least one).
    """
    library = _loaded()
    if grad_out is None and grad_pooled is None:
        raise ValueError("norm_relu_pool_backward needs grad_out or grad_pooled")
    grad_out = None if grad_out is None else grad_out.contiguous()
    grad_pooled = None if grad_pooled is None else grad_pooled.contiguous()
    _checked(xhat, rstd, gamma, beta, pooled, *(g for g in (grad_out, grad_pooled) if g is not None))
    _checked_offsets(offsets, xhat.shape[0])
    rows, features = xhat.shape
    threads = _threads(rows)
    grad_z = torch.empty_like(xhat)
    grad_base = torch.empty_like(pooled)
    partial = xhat.new_empty(threads, 2, features)
    library.vn_norm_relu_pool_backward(pooled.shape[0], features, offsets.data_ptr(), xhat.data_ptr(),
                                       rstd.data_ptr(), gamma.data_ptr(), beta.data_ptr(), pooled.data_ptr(),
                                       _pointer(grad_out), _pointer(grad_pooled), grad_z.data_ptr(),
                                       grad_base.data_ptr(), partial.data_ptr(), threads)
    grad_gamma, grad_beta = partial.sum(0)
    return grad_z, grad_base, grad_gamma, grad_beta


def subgraph_forward(
    h: torch.Tensor, offsets: torch.Tensor, weights: list[torch.Tensor], biases: list[torch.Tensor],
    gammas: list[torch.Tensor], betas: list[torch.Tensor], eps: list[float],
) -> torch.Tensor:
    """The ``[P, D]`` polyline features of a whole subgraph of ``L`` layers, for inference, in one call.

    ``h`` is the ``[V, K]`` input vectors, polyline ``p`` owning rows ``offsets[p]:offsets[p + 1]``; ``weights[l]``
    is layer ``l``'s Linear weight as torch stores it (``[D, K]`` for the first layer, ``[D, 2D]`` after it, on
    ``[h; g]``), ``biases``, ``gammas`` and ``betas`` its ``[D]`` vectors, ``eps`` its LayerNorm epsilon. Each
    thread takes its polylines through every layer a few at a time, so that no node feature goes to memory: the
    same numbers as :func:`layer_forward` layer after layer (to float32 rounding), without its ``[V, D]`` buffers.
    """
    library = _loaded()
    layers = len(weights)
    if not layers or not len(biases) == len(gammas) == len(betas) == len(eps) == layers:
        raise ValueError(f"subgraph_forward needs the same number (>= 1) of weights, biases, gammas, betas and eps, "
                         f"got {[len(x) for x in (weights, biases, gammas, betas, eps)]}")
    h = h.contiguous()
    parameters = [[t.contiguous() for t in group] for group in (weights, biases, gammas, betas)]
    _checked(h, *(t for group in parameters for t in group))
    _checked_offsets(offsets, h.shape[0])
    (rows, width), features = h.shape, weights[0].shape[0]
    if features > library.max_features:
        raise ValueError(f"native kernels take at most {library.max_features} features, got {features}")
    for layer, weight in enumerate(parameters[0]):
        expected = [features, width if layer == 0 else 2 * features]
        if list(weight.shape) != expected:
            raise ValueError(f"layer {layer}'s weight must be {expected}, got {list(weight.shape)}")
    if any(list(t.shape) != [features] for group in parameters[1:] for t in group):
        raise ValueError(f"biases, gammas and betas must be [{features}] each")
    pointers = [(ctypes.c_void_p * layers)(*(t.data_ptr() for t in group)) for group in parameters]
    eps_array = (ctypes.c_float * layers)(*eps)
    pooled = h.new_empty(offsets.shape[0] - 1, features)
    status = library.vn_subgraph_forward(rows, pooled.shape[0], layers, width, features, offsets.data_ptr(),
                                         h.data_ptr(), *pointers, eps_array, pooled.data_ptr(), _threads(rows))
    if status:
        raise MemoryError("vn_subgraph_forward could not allocate its buffers")
    return pooled
