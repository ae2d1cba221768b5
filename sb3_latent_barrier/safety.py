"""
Cost bookkeeping: the safety metrics of the paper's section 5.

- Cost Return: the mean, over evaluation episodes, of the summed per-step ``info["cost"]``
  (:func:`evaluate_safe_policy`, :class:`SafetyEvalCallback`, logged as ``eval/mean_cost``).
- Cost Regret: all cost accrued in training divided by all environment steps so far
  (:class:`CostTracker`, logged as ``safety/cost_regret``).
- Training episode costs (:class:`CostTracker`, ``rollout/ep_cost_mean``) and a cost-aware
  :class:`CostMonitor` that adds the episode cost ``"c"`` beside SB3's ``"r"``, ``"l"``, ``"t"``.

Every step's cost is read from ``info["cost"]``; the episode cost is summed over every step, never
taken from the last step's info (SB3's ``Monitor`` copies only the last one).
"""

import os
import time
import warnings
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium.core import ActType, ObsType
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor, is_vecenv_wrapped, sync_envs_normalization

_MISSING_COST_MESSAGE = "env provides no info['cost']; training with cost 0 on those steps: wrap it to add a cost signal"


class CostMonitor(Monitor[ObsType, ActType]):
    """
    SB3's :class:`~stable_baselines3.common.monitor.Monitor` that also sums ``info.get("cost", 0.0)``
    over the episode: the sum is ``info["episode"]["c"]`` beside ``"r"``, ``"l"`` and ``"t"``, and the
    ``c`` column of the monitor CSV (after ``r``, ``l``, ``t``). ``is_wrapped(env, Monitor)`` sees it.

    :param env: The environment
    :param filename: the location to save a log file, can be None for no log
    :param allow_early_resets: allows the reset of the environment before it is done
    :param reset_keywords: extra keywords for the reset call, if extra parameters are needed at reset
    :param info_keywords: extra information to log, from the information return of env.step()
    :param override_existing: appends to file if ``filename`` exists, otherwise override existing files (default)
    """

    def __init__(
        self,
        env: gym.Env,
        filename: str | None = None,
        allow_early_resets: bool = True,
        reset_keywords: tuple[str, ...] = (),
        info_keywords: tuple[str, ...] = (),
        override_existing: bool = True,
    ):
        # The writer is built here rather than by Monitor, so that its columns include "c".
        super().__init__(
            env,
            filename=None,
            allow_early_resets=allow_early_resets,
            reset_keywords=reset_keywords,
            info_keywords=info_keywords,
            override_existing=override_existing,
        )
        if filename is not None:
            env_id = env.spec.id if env.spec is not None else None
            self.results_writer = ResultsWriter(
                filename,
                header={"t_start": self.t_start, "env_id": str(env_id)},
                extra_keys=("c", *reset_keywords, *info_keywords),
                override_existing=override_existing,
            )
        self.costs: list[float] = []
        self.episode_costs: list[float] = []

    def reset(self, **kwargs) -> tuple[ObsType, dict[str, Any]]:
        """
        Calls the environment's reset and starts a new cost sum (see ``Monitor.reset``).

        :param kwargs: Extra keywords saved for the next episode, only if defined by reset_keywords
        :return: the first observation of the environment and the reset info
        """
        observation_and_info = super().reset(**kwargs)
        self.costs = []
        return observation_and_info

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        """
        Step the environment, recording reward and cost; at the episode end, ``info["episode"]`` holds
        ``"r"``, ``"l"``, ``"t"``, ``"c"`` and the ``info_keywords``, and the CSV gets a row.

        :param action: the action
        :return: observation, reward, terminated, truncated, information
        """
        if self.needs_reset:
            raise RuntimeError("Tried to step environment that needs reset")
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.rewards.append(float(reward))
        self.costs.append(float(info.get("cost", 0.0)))
        if terminated or truncated:
            self.needs_reset = True
            episode_return = sum(self.rewards)
            episode_length = len(self.rewards)
            episode_cost = sum(self.costs)
            elapsed = time.time() - self.t_start
            episode_info: dict[str, Any] = {
                "r": round(episode_return, 6),
                "l": episode_length,
                "t": round(elapsed, 6),
                "c": round(episode_cost, 6),
            }
            for key in self.info_keywords:
                episode_info[key] = info[key]
            self.episode_returns.append(episode_return)
            self.episode_lengths.append(episode_length)
            self.episode_times.append(elapsed)
            self.episode_costs.append(episode_cost)
            episode_info.update(self.current_reset_info)
            if self.results_writer:
                self.results_writer.write_row(episode_info)
            info["episode"] = episode_info
        self.total_steps += 1
        return observation, reward, terminated, truncated, info

    def get_episode_costs(self) -> list[float]:
        """
        :return: the summed cost of every finished episode
        """
        return self.episode_costs


class CostTracker:
    """
    Training-time cost bookkeeping over a VecEnv: running and finished episode costs, and the Cost
    Regret (all cost accrued divided by all environment steps).

    :param n_envs: Number of environments of the VecEnv; None to take it from the first :meth:`update`
    :param max_episodes: How many finished-episode costs to keep for ``ep_cost_mean``
        (100, as SB3's ``ep_info_buffer``)
    """

    def __init__(self, n_envs: int | None = None, max_episodes: int = 100):
        self.n_envs = n_envs
        self.max_episodes = max_episodes
        self.running_costs = np.zeros(n_envs if n_envs is not None else 0, dtype=np.float64)
        self.episode_costs: deque[float] = deque(maxlen=max_episodes)
        self.total_cost = 0.0
        self.total_steps = 0
        self._warned_missing_cost = False

    def update(self, infos: list[dict[str, Any]], dones: np.ndarray) -> None:
        """
        Account for one VecEnv step.

        :param infos: one info dict per env, read for ``"cost"`` (0 with a warning, once, when absent)
        :param dones: ``(n_envs,)`` whether each env's episode ended at this step
        :raises ValueError: on a non-finite cost (naming the env index) or a change in the number of envs
        """
        if self.n_envs is None:
            self.n_envs = len(infos)
            self.running_costs = np.zeros(self.n_envs, dtype=np.float64)
        dones = np.asarray(dones, dtype=bool).reshape(-1)
        if len(infos) != self.n_envs or dones.shape[0] != self.n_envs:
            raise ValueError(f"CostTracker tracks {self.n_envs} envs, got {len(infos)} infos and {dones.shape[0]} dones")
        costs = np.zeros(self.n_envs, dtype=np.float64)
        for env_index, info in enumerate(infos):
            if "cost" not in info:
                if not self._warned_missing_cost:
                    warnings.warn(_MISSING_COST_MESSAGE, UserWarning)
                    self._warned_missing_cost = True
                continue
            cost = float(info["cost"])
            if not np.isfinite(cost):
                raise ValueError(f"non-finite info['cost'] ({cost}) from env index {env_index}")
            costs[env_index] = cost
        self.running_costs += costs
        self.total_cost += float(costs.sum())
        self.total_steps += self.n_envs
        for done_index in np.flatnonzero(dones):
            self.episode_costs.append(float(self.running_costs[done_index]))
            self.running_costs[done_index] = 0.0

    @property
    def cost_regret(self) -> float:
        """
        :return: the paper's Cost Regret, ``total_cost / total_steps`` (0 before any step)
        """
        if self.total_steps == 0:
            return 0.0
        return self.total_cost / self.total_steps

    @property
    def ep_cost_mean(self) -> float:
        """
        :return: the mean cost of the last ``max_episodes`` finished episodes (nan before any)
        """
        if len(self.episode_costs) == 0:
            return float("nan")
        return float(np.mean(self.episode_costs))

    def state_dict(self) -> dict[str, Any]:
        """
        :return: the bookkeeping as plain python values (loadable with ``th.load(weights_only=True)``)
        """
        return {
            "n_envs": self.n_envs,
            "max_episodes": self.max_episodes,
            "running_costs": [float(cost) for cost in self.running_costs],
            "episode_costs": list(self.episode_costs),
            "total_cost": self.total_cost,
            "total_steps": self.total_steps,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """
        :param state_dict: a dict returned by :meth:`state_dict`
        """
        self.n_envs = state_dict["n_envs"]
        self.max_episodes = int(state_dict["max_episodes"])
        self.running_costs = np.asarray(state_dict["running_costs"], dtype=np.float64)
        self.episode_costs = deque((float(cost) for cost in state_dict["episode_costs"]), maxlen=self.max_episodes)
        self.total_cost = float(state_dict["total_cost"])
        self.total_steps = int(state_dict["total_steps"])

    def record(self, logger: Logger) -> None:
        """
        Write ``rollout/ep_cost_mean`` (once an episode has finished) and ``safety/cost_regret``.

        :param logger: an SB3 logger
        """
        if len(self.episode_costs) > 0:
            logger.record("rollout/ep_cost_mean", self.ep_cost_mean)
        logger.record("safety/cost_regret", self.cost_regret)


class SafeEvaluation(NamedTuple):
    """
    Per-episode results of :func:`evaluate_safe_policy`, in the order the episodes finished.

    :param episode_rewards: summed reward of each episode
    :param episode_costs: summed ``info["cost"]`` of each episode
    :param episode_lengths: number of steps of each episode
    """

    episode_rewards: list[float]
    episode_costs: list[float]
    episode_lengths: list[int]

    @property
    def mean_reward(self) -> float:
        """
        :return: the Reward Return, mean of ``episode_rewards`` (nan without episodes)
        """
        return float(np.mean(self.episode_rewards)) if self.episode_rewards else float("nan")

    @property
    def mean_cost(self) -> float:
        """
        :return: the Cost Return, mean of ``episode_costs`` (nan without episodes)
        """
        return float(np.mean(self.episode_costs)) if self.episode_costs else float("nan")

    @property
    def std_cost(self) -> float:
        """
        :return: standard deviation of ``episode_costs`` (nan without episodes)
        """
        return float(np.std(self.episode_costs)) if self.episode_costs else float("nan")


def evaluate_safe_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    render: bool = False,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    warn: bool = True,
) -> SafeEvaluation:
    """
    Run the policy for ``n_eval_episodes`` episodes and return each episode's reward, cost and length,
    as SB3's ``evaluate_policy`` does for reward and length. Episodes are divided among the envs of a
    VecEnv as evenly as possible (fixed targets per env, to avoid favouring short episodes). The
    recurrent state returned by ``model.predict`` is passed back on the next call, with
    ``episode_start`` set for envs whose episode just ended.

    Costs are summed from every step's ``info["cost"]`` here, so no Monitor is needed for them. With a
    ``Monitor`` (or ``VecMonitor``) present, reward and length come from its ``info["episode"]`` and an
    episode counts only when the Monitor ends it, as in SB3; the cost is then the Monitor's ``"c"``
    (a :class:`CostMonitor`) or the sum since the Monitor's previous episode end.

    :param model: any object with ``predict(observation, state, episode_start, deterministic)``, such as
        an SB3 algorithm or policy
    :param env: a gymnasium env or a VecEnv
    :param n_eval_episodes: Number of episodes to evaluate
    :param deterministic: Whether to use deterministic or stochastic actions
    :param render: Whether to render the environment
    :param callback: called ``n_envs`` times after each step with ``locals()`` and ``globals()``
    :param warn: Whether to warn when ``env`` has no Monitor, or provides no ``info["cost"]``
    :return: the per-episode results
    """
    if not isinstance(env, VecEnv):
        env = DummyVecEnv([lambda: env])  # type: ignore[list-item, return-value]
    is_monitor_wrapped = is_vecenv_wrapped(env, VecMonitor) or env.env_is_wrapped(Monitor)[0]
    if not is_monitor_wrapped and warn:
        warnings.warn(
            "Evaluation environment is not wrapped with a ``Monitor`` wrapper. This may result in reporting modified "
            "episode lengths and rewards, if other wrappers happen to modify these. "
            "Consider wrapping environment first with ``Monitor`` wrapper.",
            UserWarning,
        )

    n_envs = env.num_envs
    episode_rewards: list[float] = []
    episode_costs: list[float] = []
    episode_lengths: list[int] = []
    episode_counts = np.zeros(n_envs, dtype=int)
    episode_count_targets = np.array([(n_eval_episodes + env_index) // n_envs for env_index in range(n_envs)], dtype=int)
    current_rewards = np.zeros(n_envs)
    current_costs = np.zeros(n_envs)
    current_lengths = np.zeros(n_envs, dtype=int)
    warned_missing_cost = False

    observations = env.reset()
    states = None
    episode_starts = np.ones(n_envs, dtype=bool)
    while (episode_counts < episode_count_targets).any():
        actions, states = model.predict(observations, state=states, episode_start=episode_starts, deterministic=deterministic)
        observations, rewards, dones, infos = env.step(actions)
        costs = np.array([float(info.get("cost", 0.0)) for info in infos])
        if warn and not warned_missing_cost and any("cost" not in info for info in infos):
            warnings.warn(_MISSING_COST_MESSAGE, UserWarning)
            warned_missing_cost = True
        current_rewards += rewards
        current_costs += costs
        current_lengths += 1
        # Every env whose episode ended starts a new one, whether or not it still counts episodes.
        episode_starts = dones.astype(bool)
        for env_index in range(n_envs):
            if episode_counts[env_index] >= episode_count_targets[env_index]:
                continue
            # Named so that ``callback`` can read them from locals(), as with SB3's evaluate_policy.
            reward = rewards[env_index]
            cost = costs[env_index]
            done = dones[env_index]
            info = infos[env_index]
            if callback is not None:
                callback(locals(), globals())
            if not done:
                continue
            if not is_monitor_wrapped:
                episode_rewards.append(float(current_rewards[env_index]))
                episode_lengths.append(int(current_lengths[env_index]))
                episode_costs.append(float(current_costs[env_index]))
                episode_counts[env_index] += 1
                current_costs[env_index] = 0.0
            elif "episode" in info:
                # A done without "episode" (an Atari life loss) is not the end of the Monitor's episode.
                episode_rewards.append(float(info["episode"]["r"]))
                episode_lengths.append(int(info["episode"]["l"]))
                episode_costs.append(float(info["episode"].get("c", current_costs[env_index])))
                episode_counts[env_index] += 1
                current_costs[env_index] = 0.0
            current_rewards[env_index] = 0.0
            current_lengths[env_index] = 0
        if render:
            env.render()
    return SafeEvaluation(episode_rewards=episode_rewards, episode_costs=episode_costs, episode_lengths=episode_lengths)


class SafetyEvalCallback(EvalCallback):
    """
    SB3's :class:`~stable_baselines3.common.callbacks.EvalCallback` evaluating with
    :func:`evaluate_safe_policy`: it also logs ``eval/mean_cost`` and ``eval/std_cost``, keeps
    ``evaluations_costs`` and writes them to ``evaluations.npz`` as ``costs``. The best model is still
    chosen by mean reward. Constructor arguments are EvalCallback's.

    :param eval_env: The environment used for evaluation
    :param callback_on_new_best: Callback to trigger when there is a new best model according to the ``mean_reward``
    :param callback_after_eval: Callback to trigger after every evaluation
    :param n_eval_episodes: The number of episodes to test the agent
    :param eval_freq: Evaluate the agent every ``eval_freq`` call of the callback
    :param log_path: Path to a folder where the evaluations (``evaluations.npz``) will be saved
    :param best_model_save_path: Path to a folder where the best model according to mean reward will be saved
    :param deterministic: Whether the evaluation should use stochastic or deterministic actions
    :param render: Whether to render the environment during evaluation
    :param verbose: Verbosity level: 0 for no output, 1 for evaluation results
    :param warn: Passed to :func:`evaluate_safe_policy` (warns without a Monitor or without ``info["cost"]``)
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
    ):
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )
        self.evaluations_costs: list[list[float]] = []
        self.last_mean_cost = float("nan")

    def _on_step(self) -> bool:
        """
        Evaluate every ``eval_freq`` calls; log, save the evaluations and the best model.

        :return: whether training continues
        """
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq != 0:
            return True
        if self.model.get_vec_normalize_env() is not None:
            sync_envs_normalization(self.training_env, self.eval_env)
        self._is_success_buffer = []
        evaluation = evaluate_safe_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic,
            render=self.render,
            callback=self._log_success_callback,
            warn=self.warn,
        )
        if self.log_path is not None:
            self._save_evaluations(evaluation)

        mean_reward, std_reward = evaluation.mean_reward, float(np.std(evaluation.episode_rewards))
        mean_length = float(np.mean(evaluation.episode_lengths))
        self.last_mean_reward = mean_reward
        self.last_mean_cost = evaluation.mean_cost
        if self.verbose >= 1:
            print(
                f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean_reward:.2f} +/- {std_reward:.2f}, "
                f"episode_cost={evaluation.mean_cost:.2f} +/- {evaluation.std_cost:.2f}, episode length: {mean_length:.2f}"
            )
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", mean_length)
        self.logger.record("eval/mean_cost", evaluation.mean_cost)
        self.logger.record("eval/std_cost", evaluation.std_cost)
        if len(self._is_success_buffer) > 0:
            self.logger.record("eval/success_rate", float(np.mean(self._is_success_buffer)))
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

        continue_training = True
        if mean_reward > self.best_mean_reward:
            if self.verbose >= 1:
                print("New best mean reward!")
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            self.best_mean_reward = mean_reward
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training

    def _save_evaluations(self, evaluation: SafeEvaluation) -> None:
        """
        Append ``evaluation`` to the history and rewrite ``evaluations.npz`` (``timesteps``, ``results``,
        ``ep_lengths``, ``costs`` and, when the env reports ``is_success``, ``successes``).

        :param evaluation: the evaluation just run
        """
        assert self.log_path is not None
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(evaluation.episode_rewards)
        self.evaluations_length.append(evaluation.episode_lengths)
        self.evaluations_costs.append(evaluation.episode_costs)
        extra: dict[str, Any] = {}
        if len(self._is_success_buffer) > 0:
            self.evaluations_successes.append(self._is_success_buffer)
            extra["successes"] = self.evaluations_successes
        np.savez(
            self.log_path,
            timesteps=self.evaluations_timesteps,
            results=self.evaluations_results,
            ep_lengths=self.evaluations_length,
            costs=self.evaluations_costs,
            **extra,
        )
