"""The frame path of the runtime: sources → crop plan → engine → sinks.

- :mod:`.sources`: :class:`FrameSource` (Zenoh image keys, ROS 2 image topics, folders)
  and the registry of ``[[sources]]`` kinds;
- :mod:`.crop_plan`: :class:`CropPlan`, a frame's crops decided once from its ROIs and size;
- :mod:`.camera_worker`: one camera's worker, from its inbox to a :class:`ServedFrame`;
- :mod:`.served`: :class:`ServedFrame`, what every output gets;
- :mod:`.sinks`: :class:`FrameSink`, the :class:`SinkChain` and the built-in outputs;
- :mod:`.discovery_requests`: a planner's requests for every crop of the next frames.
"""

from .crop_plan import CropPlan, plan_crops
from .served import ServedFrame
from .sinks import FrameSink, SinkChain
from .sources import FrameSource, SourceContext, build_sources, register_source

__all__ = ["CropPlan", "FrameSink", "FrameSource", "ServedFrame", "SinkChain", "SourceContext", "build_sources",
           "plan_crops", "register_source"]
