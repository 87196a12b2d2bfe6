"""PPO's learner with the critic on an Adam of its own (docs/method.md §5, §8 "The critic's step").

RLlib's PPO steps the policy and the value network with one Adam at one learning rate. At the
paper's 5e-5 and 2 × 70 minibatch updates per 9000-step batch, a value network moves too little
per iteration to follow returns whose mean drifts by several units as the policy improves (the
ring safety leader with the ``beyond_zone`` Forming term: explained variance 0.008 over its last
10 iterations). ``critic_lr`` gives the value network (its encoder and head) an Adam of its own
at that rate; the policy keeps ``lr``. The loss is PPO's: only the step each network takes changes.
"""
from __future__ import annotations

from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner

CRITIC_LR_KEY = "critic_lr"  # in AlgorithmConfig.learner_config_dict
# the parameters of RLlib's default PPO module (vf_share_layers off) that only the value uses
CRITIC_PREFIXES = ("encoder.critic_encoder.", "vf.")


def critic_parameter_names(names) -> tuple[list[str], list[str]]:
    """Split parameter names into (policy, critic) by CRITIC_PREFIXES; an error if no name is the
    critic's (a shared encoder has no separate value network to step)."""
    names = list(names)
    critic = [n for n in names if n.startswith(CRITIC_PREFIXES)]
    if not critic:
        raise ValueError("critic_lr: the module has no separate value network (vf_share_layers must be off)")
    return [n for n in names if n not in critic], critic


class CriticStepPPOLearner(PPOTorchLearner):
    """PPOTorchLearner with two Adams per module when ``learner_config_dict["critic_lr"]`` is set:
    "policy" at ``lr`` over the policy's parameters and "critic" at ``critic_lr`` over the value
    network's. Without it, RLlib's one optimizer."""

    def configure_optimizers_for_module(self, module_id, config=None) -> None:
        critic_lr = (config.learner_config_dict or {}).get(CRITIC_LR_KEY)
        if critic_lr is None:
            super().configure_optimizers_for_module(module_id, config)
            return
        import torch

        params = dict(self._module[module_id].named_parameters())
        policy_names, critic_names = critic_parameter_names(params)
        for name, names, lr in (("policy", policy_names, config.lr), ("critic", critic_names, critic_lr)):
            group = [params[n] for n in names]
            self.register_optimizer(module_id=module_id, optimizer_name=name, optimizer=torch.optim.Adam(group),
                                    params=group, lr_or_lr_schedule=lr)
