"""Training loops: controller DQN (later: Reptile meta-training, few-shot finetuning)."""

from mdrc_rl.trainers.controller_dqn import ControllerTrainConfig, ControllerTrainer

__all__ = ["ControllerTrainConfig", "ControllerTrainer"]
