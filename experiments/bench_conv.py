"""The encoder's convolutions alone: ms per layer, forward and forward + gradients, by form.

    python experiments/bench_conv.py [--batch 512] [--seeds 5] [--size 84] [--dtype bfloat16]

Shapes are G_f's (3x3, 32 channels, strides 2,1,1,1, VALID) on (size, size, 9) frames. Forms:
`plain` (one seed, `lax.conv_general_dilated`), `pad16` (one seed, the first layer's 9 input
channels zero-padded to 16, its kernel too: the same function, a tensor-core friendly shape),
`grouped` (S seeds vmapped: one grouped conv) and `seedwise` (S seeds vmapped through
`networks.conv.seedwise_conv`: one plain conv per seed). "grad" is the gradient of a scalar of
the output with respect to the kernel and (except the first layer, whose input is data) the
input. Each timed call is a jitted `lax.scan` of `--reps` calls on two alternating inputs. JSON out.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import timing  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16"])
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--forms", nargs="+", default=["plain", "pad16", "grouped", "seedwise"])
    p.add_argument("--out", default="bench_results/bench_conv.json")
    return p.parse_args(argv)


def layer_shapes(size: int, channels: int = 32, layers: int = 4):
    """[(in side, in channels, stride)] of G_f's convs."""
    shapes, side, c = [], size, 9
    for i in range(layers):
        stride = 2 if i == 0 else 1
        shapes.append((side, c, stride))
        side = (side - 3) // stride + 1
        c = channels
    return shapes


def main(argv=None):
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from cibc_jax.networks.conv import DIMENSIONS, seedwise_conv

    dtype = jnp.dtype(args.dtype)
    print(f"device: {timing.device_label()}; jax {jax.__version__}", flush=True)
    rows = []
    for layer, (side, cin, stride) in enumerate(layer_shapes(args.size)):
        strides = (stride, stride)

        def plain(x, w):
            return jax.lax.conv_general_dilated(x, w, strides, "VALID", dimension_numbers=DIMENSIONS)

        def pad16(x, w):
            extra = (-x.shape[-1]) % 16
            x = jnp.pad(x, ((0, 0),) * 3 + ((0, extra),))
            w = jnp.pad(w, ((0, 0),) * 2 + ((0, extra), (0, 0)))
            return plain(x, w)

        convs = {"plain": plain, "pad16": pad16, "grouped": jax.vmap(plain),
                 "seedwise": jax.vmap(seedwise_conv(strides, "VALID"))}
        for form in args.forms:
            if form == "pad16" and cin % 16 == 0:
                continue
            s = args.seeds if form in ("grouped", "seedwise") else 1
            lead = (s,) if s > 1 or form in ("grouped", "seedwise") else ()
            k = jax.random.split(jax.random.PRNGKey(layer), 3)
            xs = jax.random.uniform(k[0], (2,) + lead + (args.batch, side, side, cin), dtype)
            w = (jax.random.normal(k[1], lead + (3, 3, cin, 32)) * 0.1).astype(dtype)
            conv = convs[form]

            def loss(w, x):
                return jnp.sum(conv(x, w).astype(jnp.float32) ** 2)

            grad = jax.grad(loss, argnums=(0,) if layer == 0 else (0, 1))
            for what, fn in (("forward", lambda w, x: conv(x, w)), ("grad", grad)):
                def run(w, xs, fn=fn):
                    # The carry is each call's whole output (nothing reduces it, nothing is dead).
                    def body(_, i):
                        return fn(w, xs[i % 2]), None
                    init = jax.tree.map(jnp.zeros_like, jax.eval_shape(fn, w, xs[0]))
                    return jax.lax.scan(body, init, jnp.arange(args.reps))[0]
                sec, first, _ = timing.time_call(jax.jit(run), w, xs, repeats=5)
                ms = 1e3 * sec / args.reps
                rows.append(dict(layer=layer, side=side, cin=cin, stride=stride, form=form, seeds=s, what=what,
                                 batch=args.batch, dtype=args.dtype, ms=ms, ms_per_seed=ms / s))
                print(f"conv{layer} {side}x{side}x{cin} s{stride} {form:8s} S={s} {what:7s}: {ms:7.3f} ms "
                      f"({ms / s:.3f} per seed; first {first:.1f}s)", flush=True)
                timing.save(args.out, dict(rows=rows))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    sys.exit(main())
