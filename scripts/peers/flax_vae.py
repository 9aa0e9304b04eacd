#!/usr/bin/env python3
"""The peer of `flowret bench vae`: flowret's `small` motion VAE written in JAX/Flax (the
FlowRetrieval authors' framework), trained and run on the CPU.

  --size S --latent L --batch B --steps N [--seed 0]

The network is flowret's `small` architecture (`src/model/vae.rs`): four 3x3 convolutions of
stride 2 (32, 64, 128, 256 channels, ReLU, one pixel of zero padding) down to S/16 x S/16, a
dense head to the mean and log standard deviation of L latents (log_std clipped to [-4, 15]),
a dense layer back to the bottleneck, three nearest-neighbour 2x upsamplings each followed by a
3x3 convolution (128, 64, 32 channels, ReLU) and a last upsampling and 3x3 convolution to the
two flow channels. The loss is the mean squared error plus 1e-4 times the KL divergence
(summed over the latents, averaged over the batch); Adam at a learning rate of 3e-4. The input is a batch of 2-channel S x S fields drawn from a
normal distribution of standard deviation 3 px, as flowret's side draws its own.

Both figures exclude one warm-up call (XLA's compilation). Prints one JSON object: peer, size,
latent, batch, steps, train_samples_per_s, encode_frames_per_s.
"""

import argparse
import json
import time

CHANNELS = (32, 64, 128, 256)
LOG_STD_RANGE = (-4.0, 15.0)
BETA = 1e-4
LEARNING_RATE = 3e-4
INPUT_STD = 3.0


def build(latent, side):
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    def upsample(x):
        return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)

    class Encoder(nn.Module):
        latent: int

        @nn.compact
        def __call__(self, x):
            for c in CHANNELS:
                x = nn.relu(nn.Conv(c, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))(x))
            out = nn.Dense(2 * self.latent, name="head")(x.reshape((x.shape[0], -1)))
            mu, log_std = jnp.split(out, 2, axis=1)
            return mu, jnp.clip(log_std, *LOG_STD_RANGE)

    class Decoder(nn.Module):
        bottleneck: tuple

        @nn.compact
        def __call__(self, z):
            bh, bw, bc = self.bottleneck
            h = nn.Dense(bh * bw * bc, name="fc")(z).reshape((z.shape[0], bh, bw, bc))
            for c in reversed(CHANNELS[:-1]):
                h = nn.relu(nn.Conv(c, (3, 3), padding=((1, 1), (1, 1)))(upsample(h)))
            return nn.Conv(2, (3, 3), padding=((1, 1), (1, 1)), name="out")(upsample(h))

    class SmallVae(nn.Module):
        latent: int
        side: int

        def setup(self):
            cells = self.side // 2 ** len(CHANNELS)
            self.encoder = Encoder(self.latent)
            self.decoder = Decoder((cells, cells, CHANNELS[-1]))

        def encode(self, x):
            return self.encoder(x)

        def __call__(self, x, eps):
            mu, log_std = self.encoder(x)
            recon = self.decoder(mu + jnp.exp(log_std) * eps)
            mse = jnp.mean((recon - x) ** 2)
            kl_terms = 0.5 * (mu ** 2 + jnp.exp(2 * log_std) - 1.0) - log_std
            kl = jnp.mean(jnp.sum(kl_terms, axis=1))
            return mse + BETA * kl, mu

    return SmallVae(latent, side), jax, jnp


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--latent", type=int, default=64)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if args.size % (2 ** len(CHANNELS)):
        p.error(f"--size {args.size}: must be a multiple of {2 ** len(CHANNELS)}")

    import optax

    model, jax, jnp = build(args.latent, args.size)
    key_x, key_init, key_eps = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    x = jax.random.normal(key_x, (args.batch, args.size, args.size, 2)) * INPUT_STD
    eps = jax.random.normal(key_eps, (args.batch, args.latent))
    params = model.init(key_init, x, eps)
    tx = optax.adam(LEARNING_RATE)
    opt_state = tx.init(params)

    @jax.jit
    def train_step(params, opt_state, x, eps):
        loss, grads = jax.value_and_grad(lambda q: model.apply(q, x, eps)[0])(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def encode(params, x):
        return model.apply(params, x, method="encode")[0].sum()

    params, opt_state, loss = train_step(params, opt_state, x, eps)
    loss.block_until_ready()
    start = time.perf_counter()
    for _ in range(args.steps):
        params, opt_state, loss = train_step(params, opt_state, x, eps)
    loss.block_until_ready()
    train = args.steps * args.batch / (time.perf_counter() - start)

    encode(params, x).block_until_ready()
    start = time.perf_counter()
    for _ in range(args.steps):
        total = encode(params, x)
    total.block_until_ready()
    enc = args.steps * args.batch / (time.perf_counter() - start)
    print(json.dumps({
        "peer": f"jax {jax.__version__} flax",
        "size": args.size,
        "latent": args.latent,
        "batch": args.batch,
        "steps": args.steps,
        "train_samples_per_s": train,
        "encode_frames_per_s": enc,
    }))


if __name__ == "__main__":
    main()
