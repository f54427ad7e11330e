"""The ``tabletop`` VLA toy (docs/design.md#toy-tasks): a kinematic tabletop, a scripted expert, observations.

- :mod:`.scene`    world constants, colours and :class:`Scene`;
- :mod:`.families` the task families: scene sampling, :func:`instruction`, :func:`success`;
- :mod:`.sim`      :class:`TabletopEnv`: reset / step with 7-D actions;
- :mod:`.expert`   keyframe planning and :func:`make_demos`;
- :mod:`.observe`  :func:`render`, :func:`point_cloud`, :func:`robot_state`;
- :mod:`.encoders` the frozen image / point-cloud / state encoders;
- :mod:`.config`   :class:`TabletopTaskConfig`, :class:`Observation`, :class:`Encoded`;
- :mod:`.training_data` the demos and their encoded frames, and the frame cache on disk;
- :mod:`.task`     :class:`Tabletop`: the kit's task object (examples, presets, evaluation);
- :mod:`.rollout`  :class:`Policy`, :func:`rollout`, :func:`control_rate`.
"""

from .config import Encoded, Observation, TabletopTaskConfig
from .encoders import FrozenCloudEncoder, FrozenImageEncoder, PaletteCloudEncoder, encode_state
from .expert import Demo, Keyframe, make_demos, plan_keyframes, run_expert
from .families import WORDS, instruction, success
from .observe import STATE_DIM, point_cloud, render, robot_state
from .rollout import ControlRate, Episode, Policy, Rollout, control_rate, evaluate_rollouts, rollout
from .scene import BLOCK_SIZE, COLOURS, FAMILIES, PAD_SIZE, PALETTE, Scene
from .sim import ACTION_DIM, TabletopConfig, TabletopEnv, clip_action
from .task import Tabletop

__all__ = [
    "ACTION_DIM",
    "BLOCK_SIZE",
    "COLOURS",
    "ControlRate",
    "FAMILIES",
    "PAD_SIZE",
    "PALETTE",
    "STATE_DIM",
    "WORDS",
    "Demo",
    "Encoded",
    "Episode",
    "FrozenCloudEncoder",
    "FrozenImageEncoder",
    "Keyframe",
    "Observation",
    "PaletteCloudEncoder",
    "Policy",
    "Rollout",
    "Scene",
    "Tabletop",
    "TabletopConfig",
    "TabletopEnv",
    "TabletopTaskConfig",
    "clip_action",
    "control_rate",
    "encode_state",
    "evaluate_rollouts",
    "instruction",
    "make_demos",
    "plan_keyframes",
    "point_cloud",
    "render",
    "robot_state",
    "rollout",
    "run_expert",
    "success",
]
