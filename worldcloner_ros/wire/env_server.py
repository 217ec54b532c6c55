"""The lockstep protocol env_node speaks, without ROS: action batch in, transition batch out.

Sequence numbers make a lost or late message harmless. The server has published transition
batches ``1..seq``; an action batch must carry ``seq + 1`` (step once) or ``seq`` (the driver
never saw the reply: republish the cached one, step nothing). Anything else is rejected with a
SEQUENCE error that says to call reset, which answers with the seq to use next. ``session``
changes whenever the process restarts, so a driver can tell a restarted env from a late reply.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worldcloner_ros.envs import NovGridBatch
from worldcloner_ros.wire.codec import RejectKind, WireError
from worldcloner_ros.wire.messages import ActionBatch, EnvReset, EpisodeSummary, Expectation, NoveltyInjection, TransitionBatch
from worldcloner_ros.wire.sessions import new_session


@dataclass(frozen=True)
class StepReply:
    """What one accepted action batch produced: the wire text and, if it stepped, the batch."""

    text: str
    batch: TransitionBatch
    repeated: bool


class LockstepEnvServer:
    """Wraps a ``NovGridBatch`` for the wire."""

    def __init__(self, env: NovGridBatch, env_id: str) -> None:
        self.env = env
        self.env_id = env_id
        self.session = new_session()
        self.seq = 0
        self._last: StepReply | None = None
        self.expect = Expectation(env_id=env_id, num_envs=env.num_envs)

    def reset(self) -> str:
        """Start a new episode in every copy; reply with an ``env_reset`` payload.

        The env's constructor seed applies to the first reset; later ones continue its RNGs.
        """
        obs = self.env.reset()
        self._last = None
        layout = self.env.layouts[0]
        return EnvReset(
            seq=self.seq + 1, session=self.session, env_id=self.env_id, feature_schema=self.env.schema,
            max_steps=layout.max_steps, agent_view_size=layout.agent_view_size,
            see_through_walls=layout.see_through_walls, novelty_injected=bool(self.env.novelty_injected),
            total_steps=int(self.env.total_steps), total_episodes=int(self.env.total_episodes), obs=np.asarray(obs),
            states=np.asarray(self.env.states), layouts=np.stack([lay.static for lay in self.env.layouts]),
        ).to_wire()

    def handle_actions(self, text: str) -> StepReply:
        """Step for the next seq, republish for a repeated one; raise :class:`WireError` otherwise."""
        actions = ActionBatch.from_wire(text, self.expect)
        if actions.seq == self.seq and self._last is not None:
            return StepReply(self._last.text, self._last.batch, repeated=True)
        if actions.seq != self.seq + 1:
            raise WireError(
                RejectKind.SEQUENCE,
                f"action_batch seq {actions.seq}, expected {self.seq + 1} (or {self.seq} to repeat the last reply); "
                "call the env reset service to resynchronise",
            )
        step = self.env.step(actions.actions)
        done = np.flatnonzero(step.done)
        layouts = self.env.layouts
        new_layouts = np.stack([layouts[i].static for i in done]) if len(done) else np.zeros((0,) + layouts[0].static.shape, np.uint8)
        self.seq += 1
        batch = TransitionBatch(self.seq, self.session, self.env_id, self.env.total_steps, self.env.total_episodes, step,
                                np.asarray(self.env.states)[done], new_layouts)
        self._last = StepReply(batch.to_wire(), batch, repeated=False)
        return self._last

    def inject_novelty(self) -> str:
        """Switch every copy to post-novelty now; reply with a ``novelty_injection`` payload."""
        already = bool(self.env.novelty_injected)
        if not already:
            self.env.inject_novelty()
        return NoveltyInjection(self.env_id, bool(self.env.novelty_injected), already, int(self.env.total_steps),
                                int(self.env.total_episodes), self.seq).to_wire()

    def episode_summaries(self, batch: TransitionBatch) -> list[str]:
        """One ``episode_summary`` payload per episode that ended in ``batch``."""
        return [EpisodeSummary.of(batch, i).to_wire() for i in batch.done_rows]
