"""DQN training of Advanced-MPLight / Advanced-CoLight, the Advanced-XLight way.

One *round* is one episode collected with an epsilon-greedy policy (epsilon 0.8, times
0.95 per round, floor 0.2) into a replay buffer, then ``updates_per_round`` gradient steps
of TorchRL's ``DQNLoss`` (gamma 0.8, Adam lr 1e-3, batches of 20) and, every 5 rounds, a
hard update of the target network. 80 rounds by default.

The replay buffer holds whole-network transitions (all N intersections of one decision),
so CoLight sees its neighbours; its capacity is ``buffer_size`` *intersection* transitions
(12,000 as in the paper), i.e. ``buffer_size // N`` decisions. A batch of 20 decisions is
20 x N intersection samples for the shared network.

Every round ends with an atomic checkpoint (networks, optimiser, replay buffer, the
target updater's counter, round, logger run id). Each round's randomness is seeded from
(seed, round) and SUMO gets ``seed + round``, so a run killed after round k and resumed
with ``--resume`` ends with exactly the parameters of an uninterrupted run, online and
target network alike.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.configs.training import ControllerTrainConfig
from mdrc_rl.controllers.learned import LEARNED, checkpoint_dict, q_network_for_env, q_policy
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.io import torch_save_atomic, write_json_atomic
from mdrc_rl.scenarios.load import scenario_label, scenario_unmappable
from mdrc_rl.trainers.checkpointing import load_training_state
from mdrc_rl.trainers.loggers import finish_run, log_settings, make_logger


def run_dir(config: ControllerTrainConfig) -> Path:
    """Where a controller training run keeps its checkpoints and logs: ``out_dir/<scenario>/<controller>``."""
    return Path(config.out_dir) / scenario_label(config.scenario) / config.controller


def _add_agent_done(td: TensorDictBase) -> TensorDictBase:
    """Copy the root done flags into the agents group, where DQNLoss reads them."""
    for nested in (td, td.get(keys.NEXT)):
        n_agents = nested.get(keys.AGENTS).shape[-1]
        for root, agent in (
            (keys.DONE, keys.AGENT_DONE),
            (keys.TERMINATED, keys.AGENT_TERMINATED),
            (keys.TRUNCATED, keys.AGENT_TRUNCATED),
        ):
            flag = nested.get(root)
            nested.set(agent, flag.unsqueeze(-2).expand(*flag.shape[:-1], n_agents, 1).clone())
    return td


def target_update_counter(updater: HardUpdate) -> int:
    """Rounds since the last target-network copy, as ``HardUpdate`` counts them.

    TorchRL 0.15 keeps this count in ``HardUpdate.counter``. Saving and restoring that
    attribute, and refusing to go on without it, is what makes a resumed run copy the
    target network at the same round as an uninterrupted one (setting an attribute that
    ``HardUpdate`` does not read, as this trainer once did, fails silently).

    Raises:
        TypeError: ``updater`` has no integer ``counter`` (a TorchRL that counts elsewhere:
            its progress could not be saved, so resuming could not be exact).
    """
    counter = getattr(updater, "counter", None)
    if isinstance(counter, bool) or not isinstance(counter, int):
        raise TypeError(
            f"{type(updater).__name__} has no integer 'counter' (got {counter!r}); this TorchRL "
            f"counts target-update steps elsewhere, so a resumed run could not update the target "
            f"network at the right round. Expected torchrl 0.15's HardUpdate.counter"
        )
    return counter


def set_target_update_counter(updater: HardUpdate, counter: int) -> None:
    """Restore what :func:`target_update_counter` read.

    Raises:
        TypeError: see :func:`target_update_counter`.
        ValueError: ``counter`` outside ``[0, value_network_update_interval)``.
    """
    target_update_counter(updater)  # the attribute must exist: never set a new one silently
    interval = updater.value_network_update_interval
    if isinstance(counter, bool) or not isinstance(counter, int) or not 0 <= counter < interval:
        raise ValueError(f"target-update counter must be an int in [0, {interval}), got {counter!r}")
    updater.counter = counter


class ControllerTrainer:
    """Explicit DQN loop; ``train()`` runs (or resumes) until ``rounds`` are done.

    Args:
        config: The run's settings.
        env: Optionally an already open env (tests); by default one is made per config.
    """

    def __init__(self, config: ControllerTrainConfig, env: TrafficSignalEnv | None = None) -> None:
        self.config = config
        features, reward = LEARNED[config.controller]
        self.env = env or TrafficSignalEnv(
            config.scenario, features=features, reward=reward, episode_seconds=config.episode_seconds,
            unmappable=scenario_unmappable(config.scenario), **config.env,
        )  # fmt: skip
        if tuple(self.env.features) != features or self.env.reward_kind != reward:
            raise ValueError(
                f"{config.controller} trains on features {features} with reward {reward!r}; the env "
                f"has {self.env.features} and {self.env.reward_kind!r}"
            )
        torch.manual_seed(config.seed)
        self.q_net = q_network_for_env(config.controller, self.env)
        self.policy = q_policy(self.q_net, self.env.n_agents, len(self.env.phase_names))
        self.loss = DQNLoss(self.policy, action_space=self.env.full_action_spec[keys.ACTION], delay_value=True)
        self.loss.set_keys(
            action_value=keys.ACTION_VALUE,
            action=keys.ACTION,
            value=keys.CHOSEN_ACTION_VALUE,
            reward=keys.REWARD,
            done=keys.AGENT_DONE,
            terminated=keys.AGENT_TERMINATED,
        )
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target_updater = HardUpdate(self.loss, value_network_update_interval=config.target_update_rounds)
        target_update_counter(self.target_updater)  # fail now, not at the first checkpoint
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=config.lr)
        self.explore = EGreedyModule(
            self.env.full_action_spec[keys.ACTION],
            eps_init=config.eps_init,
            eps_end=config.eps_min,
            action_key=keys.ACTION,
        )
        capacity = max(1, config.buffer_size // self.env.n_agents)
        self.buffer = ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=config.batch_size)
        self.round = 0
        self.history: list[dict] = []
        self.run_id: str | None = None
        self.logger = None  # the run's logger once train() starts (finished by controller_run, which saves the model)
        self.train_seconds = 0.0

    # ----------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything a resumed run needs, as plain data (safe to load weights-only)."""
        return {
            "round": self.round,
            "q_net": self.q_net.state_dict(),
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "buffer": self.buffer.state_dict(),
            "target_update_counter": target_update_counter(self.target_updater),
            "history": json.dumps(self.history),
            "run_id": self.run_id,
            "train_seconds": self.train_seconds,
            "config": dataclasses.asdict(self.config),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict`'s output.

        A checkpoint without ``target_update_counter`` (written before it was saved) gets
        ``round % target_update_rounds``, the count of an uninterrupted run.

        Raises:
            ValueError: the checkpoint was made with other settings (only ``rounds``,
                ``progress``, ``logger`` and ``out_dir`` may change), or holds a
                target-update counter out of range.
        """
        saved = {k: v for k, v in state["config"].items() if k not in ("rounds", "progress", "logger", "out_dir")}
        current = {k: v for k, v in dataclasses.asdict(self.config).items() if k in saved}
        if saved != current:
            diff = {k: (saved[k], current[k]) for k in saved if saved[k] != current[k]}
            raise ValueError(f"cannot resume: the checkpoint was made with other settings {diff}")
        self.q_net.load_state_dict(state["q_net"])
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.buffer.load_state_dict(state["buffer"])
        self.round = int(state["round"])
        self.history = json.loads(state["history"])
        self.run_id = state["run_id"]
        self.train_seconds = float(state["train_seconds"])
        # HardUpdate counts rounds since the last copy. A checkpoint from before that count
        # was saved never resumed exactly; round % interval is what an uninterrupted run has.
        counter = state.get("target_update_counter", self.round % self.config.target_update_rounds)
        set_target_update_counter(self.target_updater, counter)

    @property
    def checkpoint_path(self) -> Path:
        return run_dir(self.config) / "training_state.pt"

    # ----------------------------------------------------------- loop
    def train(self, resume: bool = False) -> list[dict]:
        cfg = self.config
        if resume and self.checkpoint_path.exists():
            self.load_state_dict(load_training_state(self.checkpoint_path))
        elif self.checkpoint_path.exists() and not resume:
            raise ValueError(
                f"{self.checkpoint_path} exists: pass resume=True (--resume) to continue it, or "
                f"choose another out_dir"
            )
        if self.run_id is None:
            self.run_id = f"{scenario_label(cfg.scenario)}-{cfg.controller}-s{cfg.seed}-{int(time.time())}"
        logger = self.logger = make_logger(cfg.logger, f"{scenario_label(cfg.scenario)}-{cfg.controller}", run_dir(cfg) / "logs", self.run_id)
        log_settings(logger, cfg)
        n_decisions = int(self.env.episode_seconds // self.env.decision_interval)
        explore_policy = TensorDictSequential(self.policy, self.explore)
        collector = Collector(
            self.env,
            explore_policy,
            frames_per_batch=n_decisions,
            total_frames=-1,
            reset_at_each_iter=True,
            auto_register_policy_transforms=False,
        )
        bar = tqdm(total=cfg.rounds, initial=self.round, desc=f"{scenario_label(cfg.scenario)} {cfg.controller}", disable=not cfg.progress)
        iterator = iter(collector)
        try:
            while self.round < cfg.rounds:
                start = time.perf_counter()
                r = self.round
                torch.manual_seed(cfg.seed * 1_000_003 + r)
                self.env.set_seed(cfg.seed + r)
                self.explore.eps.fill_(cfg.epsilon(r))
                data = next(iterator)
                metrics = self.env.last_episode_metrics or self.env.episode_metrics()
                self.buffer.extend(_add_agent_done(data.exclude("collector").clone()))
                loss_value = self._update()
                self.target_updater.step()
                self.round += 1
                self.train_seconds += time.perf_counter() - start
                row = {
                    "round": r,
                    "epsilon": cfg.epsilon(r),
                    "att": metrics["att"],
                    "att_bench": metrics["att_bench"],
                    "throughput": metrics["throughput"],
                    "mean_reward": float(data[keys.NEXT, keys.REWARD].mean()),
                    "loss": loss_value,
                    "train_seconds": self.train_seconds,
                }
                self.history.append(row)
                if logger is not None:
                    for key, value in row.items():
                        if key != "round":
                            logger.log_scalar(f"train/{key}", value, step=r)
                torch_save_atomic(self.state_dict(), self.checkpoint_path)
                bar.update(1)
                bar.set_postfix(att=f"{metrics['att']:.0f}", eps=f"{cfg.epsilon(r):.2f}")
        except BaseException:
            finish_run(logger)  # the run ends here; a finished one stores its model (controller_run)
            raise
        finally:
            bar.close()
            collector.shutdown(close_env=False) if hasattr(collector, "shutdown") else None
        write_json_atomic(run_dir(cfg) / "history.json", self.history)
        return self.history

    def _update(self) -> float:
        if len(self.buffer) < 1 or self.config.updates_per_round == 0:
            return float("nan")
        total = 0.0
        for _ in range(self.config.updates_per_round):
            batch = self.buffer.sample()
            loss = self.loss(batch)["loss"]
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            total += float(loss.detach())
        return total / self.config.updates_per_round

    def controller_checkpoint(self) -> dict:
        """The trained controller as a shippable checkpoint dict."""
        config = {k: v for k, v in dataclasses.asdict(self.config).items() if k != "progress"}
        config["rounds_trained"] = self.round
        config["train_seconds"] = self.train_seconds
        config["history"] = json.dumps(self.history)
        return checkpoint_dict(self.config.controller, self.env, self.q_net, config, model_kwargs={})

    def close(self) -> None:
        self.env.close()
