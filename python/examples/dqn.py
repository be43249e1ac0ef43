"""A CleanRL-style DQN on kerb_racing/CarRacing-v3, in NumPy alone (no deep-learning framework
to install), over kerb's threaded vector env.

    pip install ./python
    python python/examples/dqn.py --total-timesteps 200000

The Q-network is a small MLP on a 24x24 grayscale view of the frame; it learns to drive
a little, it is not the paper's CNN (that is `kerb train`). The algorithm reads top to
bottom: act (epsilon-greedy), store, td_target, train_step, target update.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np

import kerb_racing


@dataclass
class Args:
    """Hyperparameters, with CleanRL's names."""

    seed: int = 1
    num_envs: int = 2
    total_timesteps: int = 200_000
    learning_rate: float = 1e-3
    buffer_size: int = 50_000
    gamma: float = 0.99
    target_network_frequency: int = 500
    batch_size: int = 32
    start_e: float = 1.0
    end_e: float = 0.05
    exploration_fraction: float = 0.5
    learning_starts: int = 1_000
    train_frequency: int = 4
    hidden: int = 64


# ---------------------------------------------------------------- plumbing: observations


def preprocess(obs: np.ndarray) -> np.ndarray:
    """(N, 96, 96, 3) uint8 frames to (N, 576) float32 in [0, 1]: grayscale, the HUD bar cut,
    4x4 average pooling."""
    gray = obs[:, :84, 6:90].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    pooled = gray.reshape(len(obs), 21, 4, 21, 4).mean(axis=(2, 4))
    return (pooled / 255.0).reshape(len(obs), -1)


# ---------------------------------------------------------------- the Q-network and Adam


@dataclass
class QNetwork:
    """Two-layer MLP: features -> hidden (ReLU) -> one Q-value per action."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray

    @staticmethod
    def init(rng: np.random.Generator, inputs: int, hidden: int, actions: int) -> QNetwork:
        """He-initialised weights, zero biases."""
        return QNetwork(
            rng.normal(0, np.sqrt(2 / inputs), (inputs, hidden)).astype(np.float32),
            np.zeros(hidden, np.float32),
            rng.normal(0, np.sqrt(1 / hidden), (hidden, actions)).astype(np.float32),
            np.zeros(actions, np.float32),
        )

    def params(self) -> list[np.ndarray]:
        """The parameter arrays, in a fixed order."""
        return [self.w1, self.b1, self.w2, self.b2]

    def copy(self) -> QNetwork:
        """An independent copy (the target network)."""
        return QNetwork(*(p.copy() for p in self.params()))

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Q-values and the hidden activations the backward pass needs."""
        h = np.maximum(x @ self.w1 + self.b1, 0)
        return h @ self.w2 + self.b2, h


@dataclass
class Adam:
    """Adam (Kingma and Ba), one moment pair per parameter."""

    learning_rate: float
    m: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)
    t: int = 0

    def step(self, params: list[np.ndarray], grads: list[np.ndarray]) -> None:
        """Updates ``params`` in place."""
        if not self.m:
            self.m = [np.zeros_like(p) for p in params]
            self.v = [np.zeros_like(p) for p in params]
        self.t += 1
        for p, g, m, v in zip(params, grads, self.m, self.v):
            m[:] = 0.9 * m + 0.1 * g
            v[:] = 0.999 * v + 0.001 * g * g
            m_hat = m / (1 - 0.9**self.t)
            v_hat = v / (1 - 0.999**self.t)
            p -= self.learning_rate * m_hat / (np.sqrt(v_hat) + 1e-8)


# ---------------------------------------------------------------- replay


@dataclass
class ReplayBuffer:
    """A ring of transitions (observation features, action, reward, next features, done)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    dones: np.ndarray
    size: int = 0
    pos: int = 0

    @staticmethod
    def empty(capacity: int, features: int) -> ReplayBuffer:
        """A buffer for ``capacity`` transitions."""
        return ReplayBuffer(
            np.zeros((capacity, features), np.float32),
            np.zeros(capacity, np.int64),
            np.zeros(capacity, np.float32),
            np.zeros((capacity, features), np.float32),
            np.zeros(capacity, np.float32),
        )

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray, done: bool) -> None:
        """Stores one transition, overwriting the oldest when full."""
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.dones[i] = next_obs, done
        self.pos = (i + 1) % len(self.obs)
        self.size = min(self.size + 1, len(self.obs))

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, ...]:
        """A uniform batch."""
        idx = rng.integers(0, self.size, batch)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.dones[idx]


# ---------------------------------------------------------------- the algorithm


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    """Epsilon decays linearly from ``start_e`` to ``end_e`` over ``duration`` steps."""
    return max(end_e, start_e + (end_e - start_e) * t / duration)


def act(q: QNetwork, features: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Epsilon-greedy actions, one per env."""
    greedy = q.forward(features)[0].argmax(axis=1)
    explore = rng.random(len(features)) < epsilon
    return np.where(explore, rng.integers(0, 5, len(features)), greedy)


def td_target(target: QNetwork, rewards: np.ndarray, next_obs: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """r + gamma * max_a' Q_target(s', a') for transitions that did not end the episode."""
    return rewards + gamma * target.forward(next_obs)[0].max(axis=1) * (1 - dones)


def train_step(q: QNetwork, optimizer: Adam, batch: tuple[np.ndarray, ...], target: QNetwork, gamma: float) -> tuple[float, float]:
    """One MSE TD update; returns the loss and the mean Q-value of the taken actions."""
    obs, actions, rewards, next_obs, dones = batch
    y = td_target(target, rewards, next_obs, dones, gamma)
    values, h = q.forward(obs)
    rows = np.arange(len(obs))
    taken = values[rows, actions]
    error = taken - y
    d_values = np.zeros_like(values)
    d_values[rows, actions] = 2 * error / len(obs)
    d_h = (d_values @ q.w2.T) * (h > 0)
    grads = [obs.T @ d_h, d_h.sum(0), h.T @ d_values, d_values.sum(0)]
    optimizer.step(q.params(), grads)
    return float(np.mean(error**2)), float(taken.mean())


def train(args: Args) -> dict[str, list[float]]:
    """Trains and returns the metrics (CleanRL's keys): ``episodic_return``,
    ``episodic_length``, ``td_loss``, ``q_values``, and ``sps``."""
    rng = np.random.default_rng(args.seed)
    envs = gym.make_vec(
        kerb_racing.ENV_ID,
        num_envs=args.num_envs,
        vectorization_mode="vector_entry_point",
        continuous=False,
    )
    obs, _ = envs.reset(seed=args.seed)
    features = preprocess(obs)
    q = QNetwork.init(rng, features.shape[1], args.hidden, 5)
    target = q.copy()
    optimizer = Adam(args.learning_rate)
    buffer = ReplayBuffer.empty(args.buffer_size, features.shape[1])
    metrics: dict[str, list[float]] = {k: [] for k in ("episodic_return", "episodic_length", "td_loss", "q_values", "sps")}
    returns = np.zeros(args.num_envs)
    lengths = np.zeros(args.num_envs, np.int64)
    # NEXT_STEP autoreset: the step after an episode ends is a reset, not a transition.
    resetting = np.zeros(args.num_envs, bool)
    start = time.perf_counter()
    steps = args.total_timesteps // args.num_envs
    for step in range(steps):
        global_step = step * args.num_envs
        epsilon = linear_schedule(args.start_e, args.end_e, int(args.exploration_fraction * args.total_timesteps), global_step)
        actions = act(q, features, epsilon, rng)
        obs, rewards, terminated, truncated, _ = envs.step(actions)
        next_features = preprocess(obs)
        for i in range(args.num_envs):
            if resetting[i]:
                continue
            buffer.add(features[i], actions[i], rewards[i], next_features[i], terminated[i])
            returns[i] += rewards[i]
            lengths[i] += 1
            if terminated[i] or truncated[i]:
                metrics["episodic_return"].append(float(returns[i]))
                metrics["episodic_length"].append(float(lengths[i]))
                print(f"global_step={global_step}, episodic_return={returns[i]:.1f}")
                returns[i], lengths[i] = 0.0, 0
        resetting = terminated | truncated
        features = next_features
        if global_step >= args.learning_starts and step % args.train_frequency == 0:
            loss, q_mean = train_step(q, optimizer, buffer.sample(rng, args.batch_size), target, args.gamma)
            metrics["td_loss"].append(loss)
            metrics["q_values"].append(q_mean)
        if step % (args.target_network_frequency // args.num_envs) == 0:
            target = q.copy()
    metrics["sps"].append(steps * args.num_envs / (time.perf_counter() - start))
    envs.close()
    return metrics


def main() -> None:
    """Parses the command line (every field of ``Args`` as ``--field-name``) and trains."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for name, value in vars(Args()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    metrics = train(Args(**vars(parser.parse_args())))
    print(f"sps={metrics['sps'][-1]:.0f}, episodes={len(metrics['episodic_return'])}")


if __name__ == "__main__":
    main()
