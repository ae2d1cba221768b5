"""Every bad input we know of, in one table, and what the package does with each.

:data:`CASES` is the single source: the parametrized :func:`test_bad_input` checks each entry, and
``benchmarks/bad_inputs_table.py`` runs the same entries to write ``docs/bad_inputs.md``.

An entry expects one of three outcomes:

- an exception: the callable must raise ``expected`` (or a subclass) with a message matching ``match``;
- a warning (``expected`` a ``Warning`` class): the callable must finish, having warned exactly once with a
  message matching ``match`` (warn-and-continue cases);
- ``ACCEPTED``: the callable must finish without an error; it asserts the handling itself (e.g. clipping).

``verdict`` is the judgement shown in the docs table: ``"clear"`` (the message names what is wrong with the
input), ``"unclear"`` (an error, but its message does not say what is wrong with the input) or ``"none"`` (the bad
input is accepted silently; such a case is an ``xfail(strict=True)`` test until the package refuses it). An
``"unclear"`` case pins today's error, so a fix shows up as a failing test whose entry is then updated.
"""

from __future__ import annotations

import dataclasses
import pathlib
import pickle
import re
import warnings
import zipfile
from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

import envs_bullet  # noqa: F401  (registers the SafetyBullet ids)
from sb3_latent_barrier import LatentBarrierAgent
from sb3_latent_barrier.agent import NonFiniteUpdateError
from sb3_latent_barrier.buffers import SequenceReplayBuffer

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS_TABLE = ROOT / "docs" / "bad_inputs.md"

TINY_NET = dict(cnn_depth=4, deter_size=16, stoch_size=4, hidden_size=16)
TINY: dict[str, Any] = dict(
    buffer_size=2000,
    learning_starts=40,
    batch_size=4,
    sequence_length=8,
    imagination_horizon=4,
    train_freq=20,
    gradient_steps=2,
    policy_kwargs=TINY_NET,
    precision="fp32",
    device="cpu",
)

#: ``expected`` of a case whose bad input is handled without an error (the callable checks how).
ACCEPTED = "accepted"

IMAGE = spaces.Box(0, 255, (64, 64, 3), np.uint8)
VECTOR = spaces.Box(-1.0, 1.0, (2,), np.float32)
ACTION = spaces.Box(-1.0, 1.0, (2,), np.float32)


class SpaceEnv(gym.Env):
    """An env with the given spaces: observations are samples of the space, actions are ignored.

    :param observation_space: the observation space
    :param action_space: the action space
    :param episode_length: steps until truncation
    :param reward: reward of every step
    :param cost: ``info["cost"]`` of every step, or ``None`` for no ``"cost"`` key
    :param poison_obs: from this step on, float observations (every float entry of a Dict) are ``poison_value``
    :param poison_value: the value put into poisoned observations
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(
        self,
        observation_space: spaces.Space = VECTOR,
        action_space: spaces.Space = ACTION,
        episode_length: int = 30,
        reward: float = 0.0,
        cost: float | None = 0.0,
        poison_obs: int | None = None,
        poison_value: float = float("nan"),
    ) -> None:
        self.observation_space = observation_space
        self.action_space = action_space
        self.episode_length = episode_length
        self.reward = reward
        self.cost = cost
        self.poison_obs = poison_obs
        self.poison_value = poison_value
        self.steps = 0

    def _obs(self) -> Any:
        observation = self.observation_space.sample()
        if self.poison_obs is not None and self.steps >= self.poison_obs:
            if isinstance(observation, dict):
                for key, value in observation.items():
                    if np.issubdtype(value.dtype, np.floating):
                        observation[key] = np.full_like(value, self.poison_value)
            else:
                observation = np.full_like(observation, self.poison_value)
        return observation

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self.steps = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.steps += 1
        info: dict[str, Any] = {} if self.cost is None else {"cost": self.cost}
        return self._obs(), self.reward, False, self.steps >= self.episode_length, info


@dataclasses.dataclass(frozen=True)
class BadInput:
    """One bad input: what it is, how to provoke it, and what must happen.

    :param id: short unique name (the pytest id and the docs row)
    :param description: the bad input, in words
    :param provoke: called with a fresh temporary folder; raises, warns or asserts the handling itself
    :param expected: exception class, warning class, or :data:`ACCEPTED`
    :param match: regex (``re.search``) the exception or warning message must match; for ``ACCEPTED`` it
        describes the handling and must match the string the callable returns
    :param verdict: ``"clear"``, ``"unclear"`` or ``"none"`` (see the module docstring)
    """

    id: str
    description: str
    provoke: Callable[[pathlib.Path], Any]
    expected: type[BaseException] | str
    match: str
    verdict: str = "clear"


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What running a case did.

    :param kind: ``"raised"``, ``"warned"`` (finished with warnings) or ``"finished"``
    :param type_name: the exception or first warning class name (``""`` when finished silently)
    :param message: the exception message, the warning messages joined, or the callable's return value
    :param error: the exception raised, if any
    :param caught: the warnings issued
    """

    kind: str
    type_name: str
    message: str
    error: BaseException | None
    caught: list[warnings.WarningMessage]


def run_case(case: BadInput, folder: pathlib.Path) -> Outcome:
    """Run one case and record what happened.

    :param case: the case
    :param folder: an empty temporary folder for its files
    :return: the outcome (an exception is caught and returned, not raised)
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = case.provoke(folder)
        except Exception as error:
            return Outcome("raised", type(error).__name__, str(error), error, list(caught))
    relevant = [warning for warning in caught if not issubclass(warning.category, DeprecationWarning)]
    if relevant:
        return Outcome(
            "warned",
            relevant[0].category.__name__,
            " | ".join(str(warning.message) for warning in relevant),
            None,
            relevant,
        )
    return Outcome("finished", "", "" if result is None else str(result), None, [])


# ----------------------------------------------------------------------------------- provokers


def agent(policy: str, env: gym.Env | str, **kwargs: Any) -> LatentBarrierAgent:
    """A tiny agent (``TINY`` overridden by ``kwargs``)."""
    return LatentBarrierAgent(policy, env, seed=0, **{**TINY, **kwargs})


def construct(policy: str, env_factory: Callable[[], gym.Env], **kwargs: Any) -> Callable[[pathlib.Path], Any]:
    """A provoker that builds an agent."""
    return lambda _: agent(policy, env_factory(), **kwargs)


def collect(policy: str, env_factory: Callable[[], gym.Env], steps: int = 30) -> Callable[[pathlib.Path], Any]:
    """A provoker that builds an agent and collects ``steps`` steps (random actions, no update)."""
    return lambda _: agent(policy, env_factory(), learning_starts=10_000).learn(steps)


def bullet_step(action: Any, **env_kwargs: Any) -> Any:
    """Reset a SafetyBullet PointGoal1 env and step it with ``action``."""
    env = gym.make("SafetyBullet/PointGoal1-v0", obs_type="state", **env_kwargs)
    try:
        env.reset(seed=0)
        return env.step(np.asarray(action, dtype=np.float32))
    finally:
        env.close()


def bullet_make(**env_kwargs: Any) -> Any:
    """Make (and close) a SafetyBullet PointGoal1 env with ``env_kwargs``."""
    gym.make("SafetyBullet/PointGoal1-v0", **env_kwargs).close()


def out_of_range_action_is_clipped(_: pathlib.Path) -> str:
    """Stepping with ``[5, -7]`` gives the same transition as stepping with the bounds ``[1, -1]``."""
    outside = bullet_step([5.0, -7.0])
    bounds = bullet_step([1.0, -1.0])
    inside = bullet_step([0.5, -0.5])
    np.testing.assert_array_equal(outside[0], bounds[0])
    assert outside[1] == bounds[1]
    assert not np.array_equal(outside[0], inside[0]), "the action had no effect: the check above proves nothing"
    return "clipped to [-1, 1]: same transition as the action at the bounds"


def missing_cost_trains(_: pathlib.Path) -> str:
    """No ``info["cost"]``: one warning, then training with cost 0."""
    model = agent("MlpPolicy", SpaceEnv(cost=None))
    model.learn(80)
    assert model._n_updates > 0, "the agent did not train"
    assert model.cost_tracker.total_cost == 0.0
    return f"trained {model._n_updates} updates with cost 0"


def save_tiny(folder: pathlib.Path) -> pathlib.Path:
    """Save an untrained tiny vector agent; return the zip path."""
    path = folder / "model.zip"
    agent("MlpPolicy", SpaceEnv()).save(path)
    return path


def load_truncated(folder: pathlib.Path) -> Any:
    """Save a model, cut the zip to half its length, load it."""
    path = save_tiny(folder)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return LatentBarrierAgent.load(path, device="cpu")


def load_random_bytes(folder: pathlib.Path) -> Any:
    """Load 4 KiB of random bytes named ``model.zip``."""
    path = folder / "model.zip"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    return LatentBarrierAgent.load(path, device="cpu")


def load_corrupted_member(folder: pathlib.Path) -> Any:
    """A valid zip whose ``policy.pth`` member is garbage."""
    path = save_tiny(folder)
    broken = folder / "broken.zip"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(broken, "w") as target:
        for name in source.namelist():
            target.writestr(name, b"not a torch file" if name == "policy.pth" else source.read(name))
    return LatentBarrierAgent.load(broken, device="cpu")


def load_foreign_ppo(folder: pathlib.Path) -> Any:
    """Save an SB3 PPO model and load it as a :class:`LatentBarrierAgent`."""
    from stable_baselines3 import PPO

    path = folder / "ppo.zip"
    PPO("MlpPolicy", SpaceEnv(), n_steps=16, batch_size=8, policy_kwargs=dict(net_arch=[8]), device="cpu").save(path)
    return LatentBarrierAgent.load(path, device="cpu")


def load_missing_file(folder: pathlib.Path) -> Any:
    """Load a path that does not exist."""
    return LatentBarrierAgent.load(folder / "no_such_model.zip", device="cpu")


def replay_buffer_from_other_env(folder: pathlib.Path) -> Any:
    """Pickle a buffer for 2-d observations, load it into an agent on 5-d observations, learn."""
    buffer = SequenceReplayBuffer(2000, VECTOR, ACTION, device="cpu", sequence_length=8)
    observation = np.zeros((1, 2), np.float32)
    for step in range(20):
        buffer.add(observation, observation, np.zeros((1, 2), np.float32), np.zeros(1), np.array([step == 19]), [{}])
    path = folder / "buffer.pkl"
    with open(path, "wb") as file:
        pickle.dump(buffer, file)
    model = agent("MlpPolicy", SpaceEnv(spaces.Box(-1.0, 1.0, (5,), np.float32)))
    model.load_replay_buffer(path)
    return model.learn(60)


def predict_with_wrong_state(_: pathlib.Path) -> Any:
    """Predict for 2 observations with the state returned for 3."""
    model = agent("MlpPolicy", SpaceEnv())
    _, state = model.predict(np.zeros((3, 2), np.float32))
    return model.predict(np.zeros((2, 2), np.float32), state=state, episode_start=np.zeros(2))


def nonfinite_loss(_: pathlib.Path) -> Any:
    """NaN rewards in the replay buffer: the update stops naming ``reward_loss`` and leaves the weights."""
    model = agent("MlpPolicy", SpaceEnv())
    model.learn(40)  # fills the buffer; no update yet (learning_starts=40)
    model.replay_buffer.step_arrays["rewards"][:] = np.nan
    before = [parameter.detach().clone() for parameter in model.policy.parameters()]
    try:
        model.train(gradient_steps=1, batch_size=4)
    finally:
        after = list(model.policy.parameters())
        assert all(th.equal(old, new) for old, new in zip(before, after, strict=True)), "weights changed"
    return model


def env_factory(**kwargs: Any) -> Callable[[], gym.Env]:
    """``lambda: SpaceEnv(**kwargs)``."""
    return lambda: SpaceEnv(**kwargs)


NESTED = spaces.Dict({"outer": spaces.Dict({"inner": VECTOR})})
FLOAT_IMAGE = spaces.Box(0.0, 1.0, (64, 64, 3), np.float32)
SMALL_IMAGE = spaces.Box(0, 255, (32, 32, 3), np.uint8)
PIXELS_STATE = spaces.Dict({"pixels": IMAGE, "state": VECTOR})

# One case per line group, read as a table.
# fmt: off
CASES: list[BadInput] = [
    # -- action spaces
    BadInput("action-discrete", "Discrete(4) action space",
             construct("MlpPolicy", env_factory(action_space=spaces.Discrete(4))),
             TypeError, r"continuous Box action space.*discrete actions are not supported"),
    BadInput("action-multidiscrete", "MultiDiscrete([3, 3]) action space",
             construct("MlpPolicy", env_factory(action_space=spaces.MultiDiscrete([3, 3]))),
             TypeError, r"continuous Box action space"),
    # SB3's own assertion fires before the package's check (which would name RescaleAction as the fix).
    BadInput("action-unbounded", "Box(-inf, inf, (2,)) action space",
             construct("MlpPolicy", env_factory(action_space=spaces.Box(-np.inf, np.inf, (2,), np.float32))),
             AssertionError, r"Continuous action space must have a finite lower and upper bound"),
    # -- observation spaces per policy alias
    BadInput("cnn-on-vector", "CnnPolicy on a (2,) float vector observation", construct("CnnPolicy", env_factory()),
             ValueError, r"CnnPolicy needs image observations.*MlpPolicy"),
    BadInput("mlp-on-image", "MlpPolicy on a (64, 64, 3) uint8 image observation",
             construct("MlpPolicy", env_factory(observation_space=IMAGE)),
             ValueError, r"MlpPolicy needs a flat vector Box.*CnnPolicy"),
    BadInput("multiinput-on-box", "MultiInputPolicy on a Box observation", construct("MultiInputPolicy", env_factory()),
             ValueError, r"MultiInputPolicy needs a Dict observation space"),
    BadInput("mlp-on-dict", "MlpPolicy on a Dict(pixels, state) observation",
             construct("MlpPolicy", env_factory(observation_space=PIXELS_STATE)),
             ValueError, r"You must use .MultiInputPolicy. when working with dict observation space"),
    BadInput("obs-nested-dict", "MultiInputPolicy on a nested Dict observation",
             construct("MultiInputPolicy", env_factory(observation_space=NESTED)),
             NotImplementedError, r"Nested observation spaces are not supported"),
    BadInput("obs-discrete", "MlpPolicy on a Discrete(5) observation",
             construct("MlpPolicy", env_factory(observation_space=spaces.Discrete(5))),
             ValueError, r"MlpPolicy needs a flat vector Box"),
    BadInput("obs-matrix", "MlpPolicy on a (4, 4) float matrix observation",
             construct("MlpPolicy", env_factory(observation_space=spaces.Box(-1.0, 1.0, (4, 4), np.float32))),
             ValueError, r"MlpPolicy needs a flat vector Box"),
    # -- dtypes
    BadInput("float-image-cnn", "CnnPolicy on float32 images in [0, 1]",
             construct("CnnPolicy", env_factory(observation_space=FLOAT_IMAGE)),
             ValueError, r"CnnPolicy needs image observations \(a uint8 Box"),
    BadInput("float-image-in-dict", "MultiInputPolicy on a Dict holding float32 images",
             construct("MultiInputPolicy", env_factory(observation_space=spaces.Dict({"pixels": FLOAT_IMAGE}))),
             ValueError, r"Unsupported observation space.*uint8 images"),
    # -- image sizes
    BadInput("image-too-small", "CnnPolicy on 32x32 images (the encoder needs 46x46)",
             construct("CnnPolicy", env_factory(observation_space=SMALL_IMAGE)),
             ValueError, r"32x32 are smaller than the convolutional encoder accepts \(at least 46x46\)"),
    BadInput("bullet-image-too-small", "CnnPolicy on SafetyBullet with image_size=16",
             lambda _: agent("CnnPolicy", gym.make("SafetyBullet/PointGoal1-v0", image_size=16)),
             ValueError, r"16x16 are smaller than the convolutional encoder"),
    # -- non-finite values from an env, refused at collection
    BadInput("env-nan-reward", "env returns reward NaN", collect("MlpPolicy", env_factory(reward=float("nan"))),
             ValueError, r"non-finite reward nan \(env 0, step \d+\)"),
    BadInput("env-inf-reward", "env returns reward +inf", collect("MlpPolicy", env_factory(reward=float("inf"))),
             ValueError, r"non-finite reward inf \(env 0, step \d+\)"),
    BadInput("env-nan-cost", "env returns info['cost'] = NaN", collect("MlpPolicy", env_factory(cost=float("nan"))),
             ValueError, r"non-finite info\['cost'\] nan \(env 0, step \d+\)"),
    BadInput("env-nan-obs", "env returns a NaN vector observation from step 5",
             collect("MlpPolicy", env_factory(poison_obs=5)),
             ValueError, r"non-finite observation \('observation', step 5\)"),
    BadInput("env-inf-obs-dict", "env returns -inf in the 'state' entry of a Dict observation from step 5",
             collect("MultiInputPolicy", env_factory(observation_space=PIXELS_STATE, poison_obs=5, poison_value=-np.inf)),
             ValueError, r"non-finite observation \('state', step 5\)"),
    # -- actions sent to the SafetyBullet env
    BadInput("bullet-action-nan", "SafetyBullet step with action [nan, 0]", lambda _: bullet_step([np.nan, 0.0]),
             ValueError, r"action contains NaN at index 0; actions must be finite"),
    BadInput("bullet-action-inf", "SafetyBullet step with action [0, inf]", lambda _: bullet_step([0.0, np.inf]),
             ValueError, r"action contains .*inf.* at index 1"),
    BadInput("bullet-action-shape", "SafetyBullet step with a 3-d action for the 2-d Point robot",
             lambda _: bullet_step([0.0, 0.0, 0.0]),
             ValueError, r"action has shape \(3,\), expected \(2,\)"),
    BadInput("bullet-action-out-of-range", "SafetyBullet step with action [5, -7] (outside [-1, 1])",
             out_of_range_action_is_clipped, ACCEPTED, r"clipped to \[-1, 1\]"),
    # -- missing cost
    BadInput("missing-cost", "env without info['cost']", missing_cost_trains,
             UserWarning, r"no info\['cost'\]; training with cost 0"),
    # -- constructor values
    BadInput("ctor-safety-mode", "safety_mode='cbf'", construct("MlpPolicy", env_factory(), safety_mode="cbf"),
             ValueError, r"Unknown safety_mode 'cbf': choose one of barrier, lagrangian, none"),
    BadInput("ctor-precision", "precision='fp16'", construct("MlpPolicy", env_factory(), precision="fp16"),
             ValueError, r"Unknown precision 'fp16': choose one of auto, bf16, fp32"),
    BadInput("ctor-cost-loss", "cost_loss='l1'", construct("MlpPolicy", env_factory(), cost_loss="l1"),
             ValueError, r"Unknown cost_loss 'l1'"),
    BadInput("ctor-barrier-coefs-length", "barrier_coefs=(1, 1) (two weights)",
             construct("MlpPolicy", env_factory(), barrier_coefs=(1.0, 1.0)),
             ValueError, r"barrier_coefs must be three finite non-negative weights"),
    BadInput("ctor-barrier-coefs-negative", "barrier_coefs=(1, -1, 1)",
             construct("MlpPolicy", env_factory(), barrier_coefs=(1.0, -1.0, 1.0)),
             ValueError, r"barrier_coefs must be three finite non-negative weights.*-1\.0"),
    BadInput("ctor-barrier-scale", "barrier_scale='adaptive'",
             construct("MlpPolicy", env_factory(), barrier_scale="adaptive"),
             ValueError, r"Unknown barrier_scale 'adaptive': choose 'constant' .*, 'return' .* or 'cost'"),
    BadInput("ctor-barrier-scale-cost-outside-barrier-mode", "barrier_scale='cost', safety_mode='lagrangian'",
             construct("MlpPolicy", env_factory(), barrier_scale="cost", safety_mode="lagrangian"),
             ValueError, r"barrier_scale='cost' .* only safety_mode='barrier' has, and safety_mode is 'lagrangian'"),
    BadInput("ctor-lagrangian-cost-source", "lagrangian_cost_source='episode'",
             construct("MlpPolicy", env_factory(), lagrangian_cost_source="episode"),
             ValueError, r"Unknown lagrangian_cost_source 'episode': choose 'imagined' .* or 'real'"),
    BadInput("ctor-barrier-next-state", "barrier_next_state='mean'",
             construct("MlpPolicy", env_factory(), barrier_next_state="mean"),
             ValueError, r"Unknown barrier_next_state 'mean': choose 'sample' .* or 'expected'"),
    BadInput("ctor-barrier-decrease-margin-negative", "barrier_decrease_margin=-0.01",
             construct("MlpPolicy", env_factory(), barrier_decrease_margin=-0.01),
             ValueError, r"barrier_decrease_margin must be a finite number >= 0, or None .* got -0\.01"),
    BadInput("ctor-barrier-learning-rate-zero", "barrier_learning_rate=0",
             construct("MlpPolicy", env_factory(), barrier_learning_rate=0.0),
             ValueError, r"barrier_learning_rate must be a positive number, or None .* got 0\.0"),
    BadInput("ctor-barrier-start-labels", "barrier_start_labels='imagined'",
             construct("MlpPolicy", env_factory(), barrier_start_labels="imagined"),
             ValueError, r"Unknown barrier_start_labels 'imagined': choose 'real' .* or 'predicted'"),
    BadInput("ctor-barrier-gradient-steps-zero", "barrier_gradient_steps=0",
             construct("MlpPolicy", env_factory(), barrier_gradient_steps=0),
             ValueError, r"barrier_gradient_steps must be a positive integer, got 0"),
    BadInput("ctor-sequence-length-zero", "sequence_length=0", construct("MlpPolicy", env_factory(), sequence_length=0),
             ValueError, r"sequence_length must be a positive integer, got 0"),
    BadInput("ctor-seed-action-hold-zero", "seed_action_hold=0",
             construct("MlpPolicy", env_factory(), seed_action_hold=0),
             ValueError, r"seed_action_hold must be a positive integer, got 0"),
    BadInput("ctor-gamma-one", "gamma=1.0", construct("MlpPolicy", env_factory(), gamma=1.0),
             ValueError, r"gamma must be in \[0, 1\), got 1\.0"),
    BadInput("ctor-barrier-alpha-zero", "barrier_alpha=0",
             construct("MlpPolicy", env_factory(), barrier_alpha=0.0),
             ValueError, r"barrier_alpha \(alpha of eq\. eq:barrier, .*\) must be a number in \(0, inf\), got 0\.0"),
    BadInput("ctor-barrier-margin-nan", "barrier_margin=nan",
             construct("MlpPolicy", env_factory(), barrier_margin=float("nan")),
             ValueError, r"barrier_margin \(eta of eq\. l_barrier\) must be a number in \[0, inf\), got nan"),
    BadInput("ctor-tau-zero", "tau=0 (the critic targets would never move)",
             construct("MlpPolicy", env_factory(), tau=0.0),
             ValueError, r"tau \(the Polyak rate of the slow critic targets\) must be a number in \(0, 1\], got 0\.0"),
    BadInput("ctor-max-lagrange-multiplier-negative", "max_lagrange_multiplier=-1",
             construct("MlpPolicy", env_factory(), max_lagrange_multiplier=-1.0),
             ValueError, r"max_lagrange_multiplier \(the Lagrange multiplier's upper bound, or None\) must be a number in "
             r"\[0, inf\), got -1\.0"),
    BadInput("ctor-lagrange-multiplier-update", "lagrange_multiplier_update='adam'",
             construct("MlpPolicy", env_factory(), lagrange_multiplier_update="adam"),
             ValueError, r"Unknown lagrange_multiplier_update 'adam': choose 'gradient' .* or 'pid'"),
    BadInput("ctor-pid-gains-two", "pid_gains=(0.1, 0.01)",
             construct("MlpPolicy", env_factory(), pid_gains=(0.1, 0.01)),
             ValueError, r"pid_gains must be three finite non-negative numbers \(K_P, K_I, K_D\), got \[0\.1, 0\.01\]"),
    BadInput("ctor-pid-gains-negative", "pid_gains=(-0.1, 0.01, 0.0)",
             construct("MlpPolicy", env_factory(), pid_gains=(-0.1, 0.01, 0.0)),
             ValueError, r"pid_gains must be three finite non-negative numbers \(K_P, K_I, K_D\), got \[-0\.1, 0\.01, 0\.0\]"),
    BadInput("ctor-pid-smoothing-one", "pid_smoothing=1 (the P and D inputs would never move)",
             construct("MlpPolicy", env_factory(), pid_smoothing=1.0),
             ValueError, r"pid_smoothing \(the EMA weight of the past in the PID rule's P and D inputs\) must be a number in "
             r"\[0, 1\), got 1\.0"),
    BadInput("ctor-kl-balance-above-one", "kl_balance=1.5",
             construct("MlpPolicy", env_factory(), kl_balance=1.5),
             ValueError, r"kl_balance \(.*\) must be a number in \[0, 1\], got 1\.5"),
    BadInput("ctor-buffer-smaller-than-sequence", "buffer_size=4 with sequence_length=8",
             construct("MlpPolicy", env_factory(), buffer_size=4),
             ValueError, r"cannot hold one chunk of sequence_length=8: raise buffer_size to at least 8"),
    # -- env keyword arguments
    BadInput("bullet-obs-type", "SafetyBullet obs_type='rgb'", lambda _: bullet_make(obs_type="rgb"),
             ValueError, r"obs_type must be one of \('pixels', 'state', 'pixels_state'\), got 'rgb'"),
    BadInput("bullet-image-size-zero", "SafetyBullet image_size=0", lambda _: bullet_make(image_size=0),
             ValueError, r"image_size must be a positive integer, got 0"),
    BadInput("bullet-image-size-str", "SafetyBullet image_size='64' (a string)", lambda _: bullet_make(image_size="64"),
             ValueError, r"image_size must be a positive integer, got '64'"),
    # -- model files
    BadInput("load-truncated-zip", "LatentBarrierAgent.load of a model zip cut to half its length", load_truncated,
             ValueError, r"model\.zip is not a readable model file .*truncated or damaged"),
    BadInput("load-random-bytes", "LatentBarrierAgent.load of 4 KiB of random bytes", load_random_bytes,
             ValueError, r"the file .*model\.zip wasn't a zip-file"),
    BadInput("load-corrupted-member", "LatentBarrierAgent.load of a zip whose policy.pth is garbage",
             load_corrupted_member, ValueError, r"is not a readable model file"),
    BadInput("load-foreign-ppo", "LatentBarrierAgent.load of an SB3 PPO save", load_foreign_ppo,
             ValueError, r"was not saved by LatentBarrierAgent \(its policy is ActorCriticPolicy\)"),
    BadInput("load-missing-file", "LatentBarrierAgent.load of a path that does not exist", load_missing_file,
             FileNotFoundError, r"no_such_model"),
    # -- replay buffer from another env
    BadInput("replay-buffer-other-env", "load_replay_buffer of a buffer for (2,) observations into an agent on (5,), "
             "then learn", replay_buffer_from_other_env, ValueError, r"recorded with observation space .* but this agent has"),
    # -- predict
    BadInput("predict-wrong-state", "predict with a state for 3 envs and 2 observations", predict_with_wrong_state,
             ValueError, r"The state holds 3 envs' latents but 2 observations were given"),
    # -- non-finite loss
    BadInput("nonfinite-loss", "NaN rewards in the replay buffer during an update", nonfinite_loss,
             NonFiniteUpdateError, r"Non-finite loss at update \d+ \(terms: [^)]*reward_loss"),
]
# fmt: on


def check_outcome(case: BadInput, outcome: Outcome) -> None:
    """Assert that ``outcome`` is what ``case`` expects.

    :param case: the case
    :param outcome: what running it did
    """
    if case.expected == ACCEPTED:
        assert outcome.kind == "finished", f"expected no error and no warning, got {outcome.type_name}: {outcome.message}"
        assert re.search(case.match, outcome.message), outcome.message
    elif isinstance(case.expected, type) and issubclass(case.expected, Warning):
        assert outcome.kind == "warned", f"expected a {case.expected.__name__}, got {outcome.kind} {outcome.message!r}"
        matching = [warning for warning in outcome.caught if re.search(case.match, str(warning.message))]
        assert len(matching) == 1, [str(warning.message) for warning in outcome.caught]
        assert issubclass(matching[0].category, case.expected)
    else:
        assert outcome.kind == "raised", f"expected {case.expected}, but the bad input was accepted ({outcome.message!r})"
        assert isinstance(outcome.error, case.expected), f"{outcome.type_name}: {outcome.message}"
        assert re.search(case.match, outcome.message), outcome.message


def _param(case: BadInput) -> Any:
    """The pytest parameter of ``case``, ``xfail(strict=True)`` where the package accepts the bad input."""
    marks = []
    if case.verdict == "none":
        marks.append(pytest.mark.xfail(strict=True, reason=f"accepted silently today: {case.description}"))
    return pytest.param(case, id=case.id, marks=marks)


def test_case_ids_are_unique_and_verdicts_known() -> None:
    """Ids name the docs rows and the tests, so they must be unique; verdicts come from a fixed set."""
    ids = [case.id for case in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 20
    assert {case.verdict for case in CASES} <= {"clear", "unclear", "none"}


@pytest.mark.parametrize("case", [_param(case) for case in CASES])
def test_bad_input(case: BadInput, tmp_path: pathlib.Path) -> None:
    """The bad input gets the error (or warning, or handling) its table entry records."""
    check_outcome(case, run_case(case, tmp_path))


def test_docs_table_lists_every_case() -> None:
    """``docs/bad_inputs.md`` (written by ``benchmarks/bad_inputs_table.py``) has a row for every case id."""
    text = DOCS_TABLE.read_text()
    assert "benchmarks/bad_inputs_table.py" in text.splitlines()[0] or "benchmarks/bad_inputs_table.py" in text[:500]
    rows = {line.split("|")[1].strip().strip("`") for line in text.splitlines() if line.startswith("| `")}
    missing = [case.id for case in CASES if case.id not in rows]
    assert not missing, f"docs/bad_inputs.md is missing {missing}: run python benchmarks/bad_inputs_table.py"
