"""On-policy baselines: PPO, A2C and vanilla policy gradient as settings of one code path.

``PPOConfig.algorithm`` in ``{"ppo", "a2c", "pg"}`` selects the settings (``losses.settings``);
``init`` / ``update`` / ``act`` are pure; see ``agent.py`` and ``losses.py``.
"""

from dexjax.agents.ppo.agent import (
                                     ActorCritic,
                                     PPOState,
                                     Rollout,
                                     act,
                                     advantages,
                                     env_action,
                                     init,
                                     loss,
                                     network,
                                     update,
)
from dexjax.agents.ppo.losses import GAEOutput, gae, settings, surrogate_loss

__all__ = ["PPOState", "Rollout", "ActorCritic", "init", "update", "act", "env_action", "loss",
           "advantages", "network", "gae", "GAEOutput", "settings", "surrogate_loss"]
