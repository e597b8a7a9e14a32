"""hapjax: differentiable, batched forward-kinematics analysis of parallel haptic interfaces.

Analysis should run in float64: ``jax.config.update("jax_enable_x64", True)`` before use
(the command line does this). Units are millimetres, radians and seconds.
"""

from .mechanisms._base import Box as Box
from .mechanisms._base import Mechanism as Mechanism
from .mechanisms._io import actuator_jacobian as actuator_jacobian
from .mechanisms._io import default_geometry as default_geometry
from .mechanisms._io import geometry_from_dict as geometry_from_dict
from .mechanisms._io import geometry_to_dict as geometry_to_dict
from .mechanisms._io import inverse_kinematics as inverse_kinematics
from .mechanisms._io import load_geometry as load_geometry
from .mechanisms._io import load_nominals as load_nominals
from .mechanisms._io import load_table as load_table
from .mechanisms._io import mechanism_names as mechanism_names
from .mechanisms._io import rod_jacobian as rod_jacobian
from .mechanisms._io import rod_lengths as rod_lengths
from .mechanisms._io import save_geometry as save_geometry
from .mechanisms._io import sample_poses as sample_poses
from .mechanisms._io import save_nominals as save_nominals
from .mechanisms._stylus import Geometry as Geometry
from .mechanisms._delta import Delta as Delta
from .mechanisms._gough_stewart import GoughStewart as GoughStewart
from .mechanisms._stylus import centre_direction as centre_direction
from .mechanisms._stylus import hexagonal_geometry as hexagonal_geometry
from .mechanisms._stylus import nominal_pose as nominal_pose
from .mechanisms._stylus import pose_from_centre as pose_from_centre
from .mechanisms._stylus import validate_geometry as validate_geometry
from .estimator._contraction import Contraction as Contraction
from .estimator._contraction import measure_contraction as measure_contraction
from .estimator._contraction import roundoff_floor as roundoff_floor
from .mechanisms._workspace import Workspace as Workspace
from .mechanisms._workspace import default_workspace as default_workspace
from .mechanisms._workspace import grid_workspace as grid_workspace
from .mechanisms._workspace import nearest_nominal as nearest_nominal
from .mechanisms._workspace import random_directions as random_directions
from .mechanisms._workspace import sample_ball as sample_ball
from .mechanisms._workspace import sample_workspace as sample_workspace
from .mechanisms._workspace import theorem_distance as theorem_distance
from .mechanisms._workspace import workspace_coordinates as workspace_coordinates
from .estimator._native import KERNEL_ENV as KERNEL_ENV
from .estimator._native import kernel_info as kernel_info
from .estimator._solvers import Solution as Solution
from .estimator._solvers import fk_closed_form as fk_closed_form
from .estimator._solvers import fk_fixed_jacobian as fk_fixed_jacobian
from .estimator._solvers import fk_newton as fk_newton
from .estimator._status import Status as Status
from .estimator._status import status_counts as status_counts

from . import bounds as bounds

# --- theory (bounds, tracking, reproduce) ---
from .theory._reproduce import ReproduceSettings as ReproduceSettings
from .theory._reproduce import reproduce as reproduce
from .theory._tracking import MotionSettings as MotionSettings
from .theory._tracking import StepResponse as StepResponse
from .theory._tracking import TrackSettings as TrackSettings
from .theory._tracking import TrackingRun as TrackingRun
from .theory._tracking import random_trajectories as random_trajectories
from .theory._tracking import simulate_tracking as simulate_tracking
from .theory._tracking import step_response as step_response
from .theory._tracking import track as track

# --- maps ---
from .maps._maps import MapSpec as MapSpec
from .maps._maps import run_map as run_map
from .maps._run import MapResult as MapResult
from .maps._run import run_map_to as run_map_to
from .maps._maps import map_sample_metrics as map_sample_metrics

# --- design ---
from .design._design import Placement as Placement
from .design._design import evaluate_nominals as evaluate_nominals
from .design._design import held_out_set as held_out_set
from .design._design import place_nominals as place_nominals
from .design._design import smallest_count as smallest_count
from .design._table import NominalTable as NominalTable
from .design._table import TableCertificate as TableCertificate
from .design._table import certify_table as certify_table
from .design._table import smallest_certified_count as smallest_certified_count
from .design._geometry_opt import DesignConstraints as DesignConstraints
from .design._geometry_opt import GeometryConstraints as GeometryConstraints
from .design._geometry_opt import GeometryResult as GeometryResult
from .design._geometry_opt import GeometrySettings as GeometrySettings
from .design._geometry_opt import held_out_poses as held_out_poses
from .design._geometry_opt import optimize_geometry as optimize_geometry
from .design._geometry_opt import pareto_front as pareto_front
from .design._objectives import Smooth as Smooth
from .design._placement import PlacementSettings as PlacementSettings
from .design._placement import centre_nominals as centre_nominals
from .design._placement import TrainingSamples as TrainingSamples

__version__ = "0.1.0"
