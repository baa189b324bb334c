"""Convolutions in the shapes that tensor cores take, computing the same function.

cuDNN's tensor-core kernels take channel counts that are multiples of 8 (16 bytes of bf16). A
frame stack of three RGB frames has 9 channels, so the first conv of every encoder runs on a
generic kernel without them (`convolve_common_engine_float_NHWC` in the H200 profile of
docs/bench), and cuDNN pads the other 9-channel operands (the transfer networks' first and
last convs) on every call (`nhwcAddPaddingKernel`). XLA's own padding pass
(`cudnn_pad_for_convolutions`) pads f16 convolutions only, not bf16 ones.

The layouts (`conv_layout` in the agents' configs); the parameters keep their shapes in every one
(a 3x3x9x32 kernel stays 3x3x9x32), so checkpoints and the portable-CIBC interface do not change:

- `plain`: the convolution as written.
- `pad`: zero input channels (and zero kernel taps) up to a multiple of 8, and zero output
  channels of the kernel up to a multiple of 8, sliced off the output. 9 -> 16.
- `s2d` (space-to-depth) for a stride-2 conv on such channels: each 2x2 block of the input becomes
  one pixel of 4C channels, (H, W, C) -> (H/2, W/2, 4C), and the k x k stride-2 kernel becomes a
  ceil(k/2) x ceil(k/2) stride-1 kernel over the blocks, zero where the k x k kernel has no tap:
  84x84x9 -> 42x42x36, a 2x2 kernel, the same 41x41 output. Its 36 channels are then padded to 40
  and every other conv is as in `pad`.
- `auto`: `plain` on the CPU backend (no tensor cores; XLA:CPU's own kernels), `s2d` elsewhere.

Both forms multiply zeros: the first conv of the 84 px encoder does 160 (s2d) or 144 (pad)
multiply-adds per output and filter against the plain 81, and the transfer nets' last conv 16
outputs for 9. XLA counts these FLOPs; tensor cores run them at many times the generic kernel's rate.
"""
from __future__ import annotations

import re
from typing import Callable

import jax
import jax.numpy as jnp

LAYOUTS = ("auto", "plain", "pad", "s2d")
MULTIPLE = 8   # channels per tensor-core operand: 16 bytes of bf16

ConvFactory = Callable[[tuple, object], Callable]   # (strides, padding) -> conv(x, kernel) in NHWC / HWIO


def resolve(layout: str, backend: str | None = None) -> str:
    """The layout `auto` stands for on `backend` (default: JAX's); other layouts as they are."""
    if layout not in LAYOUTS:
        raise ValueError(f"conv layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout != "auto":
        return layout
    return "plain" if (backend or jax.default_backend()) == "cpu" else "s2d"


def round_up(n: int, multiple: int = MULTIPLE) -> int:
    return -(-n // multiple) * multiple


def pad_channels(x: jax.Array, axis: int, multiple: int = MULTIPLE) -> jax.Array:
    """`x` with zeros appended along `axis` up to a multiple of `multiple` (itself if it is one)."""
    axis = axis % x.ndim
    extra = round_up(x.shape[axis], multiple) - x.shape[axis]
    if not extra:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    return jnp.pad(x, widths)


def space_to_depth(x: jax.Array) -> jax.Array:
    """(N, H, W, C) -> (N, ceil(H/2), ceil(W/2), 4C): pixel (p, q) holds x[2p + r, 2q + s, c] at
    channel (2r + s) C + c (an odd side gets a zero row or column first)."""
    n, h, w, c = x.shape
    x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
    h2, w2 = x.shape[1] // 2, x.shape[2] // 2
    return x.reshape(n, h2, 2, w2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, h2, w2, 4 * c)


def space_to_depth_kernel(kernel: jax.Array) -> jax.Array:
    """A stride-2 kernel (kh, kw, C, O) -> the stride-1 kernel (ceil(kh/2), ceil(kw/2), 4C, O) over
    `space_to_depth`'s blocks: tap (u, v) at channel (2r + s) C + c is kernel[2u + r, 2v + s, c],
    zero where 2u + r >= kh or 2v + s >= kw."""
    kh, kw, c, o = kernel.shape
    kh2, kw2 = -(-kh // 2), -(-kw // 2)
    k = jnp.pad(kernel, ((0, 2 * kh2 - kh), (0, 2 * kw2 - kw), (0, 0), (0, 0)))
    return k.reshape(kh2, 2, kw2, 2, c, o).transpose(0, 2, 1, 3, 4, 5).reshape(kh2, kw2, 4 * c, o)


def explicit_pads(x_shape, kernel_shape, strides, padding) -> list[tuple[int, int]]:
    """(low, high) pads per spatial dim of 'VALID', 'SAME' or explicit pairs."""
    if isinstance(padding, str):
        return [tuple(p) for p in jax.lax.padtype_to_pads(x_shape[1:3], kernel_shape[:2], strides, padding)]
    return [tuple(p) for p in padding]


def uses_space_to_depth(layout: str, x_channels: int, strides) -> bool:
    return resolve(layout) == "s2d" and tuple(strides) == (2, 2) and x_channels % MULTIPLE != 0


def conv_in_layout(conv: ConvFactory, x: jax.Array, kernel: jax.Array, strides: tuple, padding,
                   layout: str) -> jax.Array:
    """`conv(strides, padding)(x, kernel)` (NHWC input, HWIO kernel, no bias) computed in `layout`'s
    form: the same values (to float rounding) and gradients, the output's channels the kernel's."""
    layout = resolve(layout)
    strides = tuple(strides)
    if layout == "plain":
        return conv(strides, padding)(x, kernel)
    features = kernel.shape[-1]
    crop = None
    if uses_space_to_depth(layout, x.shape[-1], strides):
        pads = explicit_pads(x.shape, kernel.shape, strides, padding)
        crop = [(x.shape[1 + d] + sum(pads[d]) - kernel.shape[d]) // 2 + 1 for d in (0, 1)]
        x = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
        x, kernel, strides, padding = space_to_depth(x), space_to_depth_kernel(kernel), (1, 1), "VALID"
    x = pad_channels(x, -1)
    kernel = pad_channels(pad_channels(kernel, 2), 3)
    y = conv(strides, padding)(x, kernel)
    if crop is not None:
        y = y[:, :crop[0], :crop[1]]   # an odd side's extra block
    return y[..., :features] if y.shape[-1] != features else y


_DEFINITION = re.compile(r"(%?[\w.-]+) = (\w+)\[([\d,]*)\]")
_ARRAY = re.compile(r"(\w+)\[([\d,]*)\]")
_OPERAND = re.compile(r"(?:(\w+)\[([\d,]*)\]\S* )?(%?[\w.-]+)")
_CONV_OP = re.compile(r"(%?[\w.-]+) = (.+?) (convolution|custom-call)\(([^)]*)\)(.*)")
_LABELS = re.compile(r"dim_labels=(\w+)_(\w+)->(\w+)")
_TARGET = re.compile(r'custom_call_target="([^"]+)"')
# cuDNN's convolution custom-calls (XLA's GPU backend) and, for each, which of the forward
# convolution's (input, kernel, output) its two operands and its result are; `dim_labels` are the
# forward convolution's in all of them.
CUDNN_CONVOLUTIONS = {
    "__cudnn$convForward": ("x", "kernel", "y"),
    "__cudnn$convBiasActivationForward": ("x", "kernel", "y"),
    "__cudnn$convBackwardInput": ("y", "kernel", "x"),
    "__cudnn$convBackwardFilter": ("x", "y", "kernel"),
}


def _dims(text: str) -> tuple:
    return tuple(int(d) for d in text.split(",") if d)


def conv_channels(hlo_text: str) -> list[dict]:
    """Each convolution of a compiled HLO module's text: its input, kernel and output shapes, the
    sizes of its channel dimensions (`channels`: the input's feature dim, the kernel's i and o, the
    output's feature dim) and its input's batch (`batch`: where a weight gradient is written as a
    convolution over the batch, the image channels sit there). `convolution` ops (XLA:CPU) and
    cuDNN's convolution custom-calls (XLA:GPU: forward, fused bias+activation, the input and
    filter gradients) alike; `kind` names which. A custom-call's shapes are those of the forward
    convolution it belongs to, so a filter gradient's `x` is the forward input. A convolution it
    cannot read, or an unknown cuDNN convolution target, raises, as does a module whose count of
    convolutions differs from those read: a check never passes on what it did not see."""
    shapes = {m.group(1): (m.group(2), _dims(m.group(3))) for m in _DEFINITION.finditer(hlo_text)}
    out = []
    for line in hlo_text.splitlines():
        m = _CONV_OP.search(line)
        if m is None:
            continue
        name, result, op, operands, attributes = m.groups()
        if op == "custom-call":
            target = _TARGET.search(attributes)
            if target is None or not target.group(1).startswith("__cudnn$conv"):
                continue
            if target.group(1) not in CUDNN_CONVOLUTIONS:
                raise ValueError(f"conv_channels does not know the cuDNN convolution {target.group(1)} ({name})")
            kind, roles = target.group(1), CUDNN_CONVOLUTIONS[target.group(1)]
        else:
            kind, roles = "convolution", ("x", "kernel", "y")
        labels, first = _LABELS.search(attributes), _ARRAY.search(result)  # a custom-call's result: (array, workspace)
        args = [(a, _dims(d)) if a else shapes.get(n) for a, d, n in _OPERAND.findall(operands)][:2]
        if labels is None or first is None or len(args) < 2 or None in args:
            raise ValueError(f"conv_channels cannot read the shapes or dim_labels of {name} ({kind})")
        found = dict(zip(roles, [args[0][1], args[1][1], _dims(first.group(2))]))
        x_shape, k_shape, y_shape = found["x"], found["kernel"], found["y"]
        x_labels, k_labels, y_labels = labels.groups()
        out.append(dict(x=x_shape, kernel=k_shape, y=y_shape, dtype=first.group(1), kind=kind,
                        batch=x_shape[x_labels.index("b")],
                        channels=(x_shape[x_labels.index("f")], k_shape[k_labels.index("i")],
                                  k_shape[k_labels.index("o")], y_shape[y_labels.index("f")])))
    cudnn = [t for t in _TARGET.findall(hlo_text) if t.startswith("__cudnn$conv")]
    expected = len(re.findall(r" convolution\(", hlo_text)) + len(cudnn)
    if expected != len(out):
        raise ValueError(f"conv_channels read {len(out)} of the module's {expected} convolutions")
    return out


def off_multiple(convs: list[dict], multiple: int = MULTIPLE) -> list[dict]:
    """The convolutions of `conv_channels` with a channel or batch dimension off `multiple`."""
    return [c for c in convs if any(n % multiple for n in (*c["channels"], c["batch"]))]
