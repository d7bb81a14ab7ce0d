"""One frame's stages onto the node's topics (:class:`FramePublisher`, the server's
:class:`~hsm_ros.serving.server.FrameOutput`)."""

from __future__ import annotations

from collections.abc import Callable

from stereo_msgs.msg import DisparityImage

from ..inference.matcher import MatchResult
from ..regions import Region
from ..serving.frames import FrameContext
from ..serving.settings import NodeSettings
from .outputs import Outputs


class FramePublisher:
    """A frame's stages onto the node's outputs: each stage's disparity, then its extra topics;
    ``stage_done(stage)`` is told after each published stage; after the answer, its companions
    (:meth:`finish`). ``answer`` is the frame's ``disparity`` message once published."""

    def __init__(self, outputs: Outputs, context: FrameContext, settings: NodeSettings, *,
                 stage_done: Callable[[int], None]) -> None:
        self._outputs = outputs
        self._context = context
        self._settings = settings
        self._stage_done = stage_done
        self.answer: DisparityImage | None = None

    @property
    def answered(self) -> bool:
        return self.answer is not None

    def publish(self, result: MatchResult, *, final: bool) -> None:
        message = self._outputs.publish_disparity(result, self._context, self._settings, final=final)
        if final:
            self.answer = message

    def follow_up(self, result: MatchResult) -> None:
        self._stage_done(result.stage)
        self._outputs.publish_stage_extras(result, self._context, self._settings)

    def finish(self, answer: MatchResult, info: dict[str, str], *,
               roi: tuple[MatchResult, Region] | None = None) -> None:
        assert self.answer is not None, "finish follows the published answer"
        self._outputs.publish_companions(answer, self._context, self.answer, info, self._settings)
        if roi is not None:
            self._outputs.publish_regions(*roi, self._context)
