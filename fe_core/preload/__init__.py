"""Stage 1 of the paper (section 2.3): the moment-driven static grip of the FE finger.

The finger is flexed by joint moments in a fixed DIP:PIP:MCP ratio under control of the mean
flexion until its normal contact force on the covered handle reaches a target grip; the
converged state is the base state the linearised vibration model starts from. By
responsibility (each module's docstring explains its part of the physics):

- ``params``: ``PreloadParams``, the grip range, the errors, ``PRELOAD_CODE_VERSION`` (part of
  the preload cache key);
- ``problem``: what is solved — the static laws, the covering as the compliant contact surface,
  the skin's P2 contact nodes, the reduced unknowns, load control by the mean flexion
  (``FlexionControl``), the HCT discs — and ``build_preload``;
- ``linear_solver``: Newton's linear solver and the element-pressure condensation;
- ``ramp``: the flexion ramp and the root search on the grip (``preload_to_grips``), and why a
  moment ratio can make the hand roll round the handle;
- ``state``: ``PreloadState`` (the grip force's definition, save/load), ``zero_state`` and the
  checks of a stored state (``equilibrium_check``, ``stiffness_modes``);
- ``post``: strains, distortion, skin overclosure, joint rotations, contact-node positions.

This package re-exports the public names; its modules import from each other, never from here.
"""
from .linear_solver import make_linear_solver
from .params import (GRIP_RANGE_N, JOINT_ORDER, PRELOAD_CODE_VERSION, SOFT_GROUPS,
                     GripNotReachedError, GripPreloadError, PreloadParams, check_grip_target)
from .post import (contact_node_positions, element_jacobian_range,
                   element_min_principal_log_strain, joint_rotations, min_principal_log_strain,
                   skin_overclosure_m)
from .problem import (FlexionControl, GripProblem, PreloadSetup, SkinP2, build_preload,
                      covering_penalty, covering_stiffness_ratio, long_term_material,
                      p2_node_segment, skin_p2, static_law, tissue_foundation_stiffness)
from .continuation import continue_preload
from .ramp import preload_to_grip, preload_to_grips, solve_flexion
from .state import PreloadState, equilibrium_check, stiffness_modes, zero_state

__all__ = ["continue_preload", "PreloadParams", "PreloadSetup", "PreloadState", "GripPreloadError",
           "GripNotReachedError", "build_preload", "solve_flexion", "preload_to_grip",
           "preload_to_grips", "FlexionControl", "equilibrium_check",
           "element_min_principal_log_strain", "element_jacobian_range",
           "zero_state", "long_term_material", "stiffness_modes", "static_law",
           "covering_stiffness_ratio", "SkinP2", "skin_p2",
           "contact_node_positions", "p2_node_segment",
           "GRIP_RANGE_N", "SOFT_GROUPS", "check_grip_target", "make_linear_solver",
           # imported by name elsewhere (fingervib, tests, bench)
           "PRELOAD_CODE_VERSION", "GripProblem", "covering_penalty", "skin_overclosure_m",
           "joint_rotations", "min_principal_log_strain", "tissue_foundation_stiffness",
           "JOINT_ORDER"]
