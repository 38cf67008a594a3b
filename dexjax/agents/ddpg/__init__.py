"""DDPG baseline (Lillicrap et al. 2016): deterministic actor, one Q critic, target networks.

``init`` / ``update`` / ``act`` are pure; see ``dexjax.agents.ddpg.agent``.
"""

from dexjax.agents.ddpg.agent import DDPGState, act, actor_loss, critic_loss, init, networks, update

__all__ = ["DDPGState", "init", "update", "act", "critic_loss", "actor_loss", "networks"]
