"""hapjax: differentiable, batched forward-kinematics analysis of parallel haptic interfaces.

Analysis should run in float64: ``jax.config.update("jax_enable_x64", True)`` before use
(the command line does this). Units are millimetres, radians and seconds.
"""

from ._geometry import Geometry as Geometry
from ._geometry import centre_direction as centre_direction
from ._geometry import default_geometry as default_geometry
from ._geometry import geometry_from_dict as geometry_from_dict
from ._geometry import geometry_to_dict as geometry_to_dict
from ._geometry import hexagonal_geometry as hexagonal_geometry
from ._geometry import load_geometry as load_geometry
from ._geometry import nominal_pose as nominal_pose
from ._geometry import pose_from_centre as pose_from_centre
from ._geometry import save_geometry as save_geometry
from ._geometry import validate_geometry as validate_geometry
from ._contraction import Contraction as Contraction
from ._contraction import measure_contraction as measure_contraction
from ._contraction import roundoff_floor as roundoff_floor
from ._kinematics import rod_jacobian as rod_jacobian
from ._kinematics import rod_lengths as rod_lengths
from ._pose import Workspace as Workspace
from ._pose import default_workspace as default_workspace
from ._pose import grid_workspace as grid_workspace
from ._pose import nearest_nominal as nearest_nominal
from ._pose import random_directions as random_directions
from ._pose import sample_ball as sample_ball
from ._pose import sample_workspace as sample_workspace
from ._pose import theorem_distance as theorem_distance
from ._pose import workspace_coordinates as workspace_coordinates
from ._solvers import Solution as Solution
from ._solvers import fk_closed_form as fk_closed_form
from ._solvers import fk_fixed_jacobian as fk_fixed_jacobian
from ._solvers import fk_newton as fk_newton
from ._status import Status as Status
from ._status import status_counts as status_counts

from . import bounds as bounds

# --- theory (bounds, tracking, reproduce) ---
from ._reproduce import ReproduceSettings as ReproduceSettings
from ._reproduce import reproduce as reproduce
from ._tracking import MotionSettings as MotionSettings
from ._tracking import TrackSettings as TrackSettings
from ._tracking import random_trajectories as random_trajectories
from ._tracking import simulate as simulate_tracking
from ._tracking import step_response as step_response
from ._tracking import track as track

# --- maps ---
from ._maps import MapSpec as MapSpec
from ._maps import run_map as run_map
from ._maps import sample_metrics as map_sample_metrics

# --- design ---
from ._design import evaluate_nominals as evaluate_nominals
from ._design import place_nominals as place_nominals
from ._design import smallest_count as smallest_count
from ._geometry_opt import GeometryConstraints as GeometryConstraints
from ._geometry_opt import GeometrySettings as GeometrySettings
from ._geometry_opt import optimize_geometry as optimize_geometry
from ._objectives import Smooth as Smooth
from ._placement import PlacementSettings as PlacementSettings
from ._placement import TrainingSamples as TrainingSamples

__version__ = "0.1.0"
