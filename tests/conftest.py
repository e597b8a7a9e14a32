"""Strict numerics for every test: float64 and strict dtype promotion.

The default run stays within a few minutes on two cores. The tests below are compile-bound
duplicates of properties that a cheaper default test already checks; they run with
``-m slow`` (the reason names the default test that covers the property).
"""

import os

import jax
import pytest

# The commands' persistent compilation cache stays off in tests (and in the commands they
# run in subprocesses) unless a test turns it on in its own folder.
os.environ.setdefault("HAPJAX_COMPILE_CACHE", "0")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

SLOW = {
    "test_design.py::test_starts_side_by_side_give_what_one_after_the_other_gives":
        "two placements of three starts (default: test_tasks_side_by_side_give_what_one_after_the_other_gives, "
        "the thread helper the starts run on, and the command's two threaded starts with one trace in "
        "test_optimize_cli's test_table_selection_writes_a_certified_table_that_map_reads)",
    "test_design.py::test_held_out_figures_do_not_depend_on_the_eigensolver":
        "default: test_native's test_sigma_e_and_its_gradient_match_the_eigh_path (the same top vector on both paths)",
    "test_map_digest.py::test_stylus_map_digest_is_pinned[ball_worst]":
        "default: the other pinned digests and test_ball's poses of a ball map",
    "test_design_mechanisms.py::test_chart_sampling_and_baselines[gough_stewart]": "default: the delta case (generic chart code)",
    "test_design_mechanisms.py::test_sigma_gradients_match_finite_differences[gough_stewart]":
        "default: the delta case (generic chart code)",
    "test_native.py::test_native_equals_the_jax_kernel[gough_stewart-float32]":
        "default: the stylus float32 case (the same float32 wrapper) and test_status_codes_equal_the_jax_kernel",
    "test_native.py::test_native_equals_the_jax_kernel[delta-float32]":
        "default: the stylus float32 case (the same float32 wrapper) and test_status_codes_equal_the_jax_kernel",
    "test_native.py::test_derivatives_equal_the_jax_kernel[stylus]":
        "default: test_tangents_equal_the_jax_kernel[stylus] (the jvp rule that reverse mode transposes, "
        "in the geometry, the measurements and the initial estimates)",
    "test_native.py::test_tangents_equal_the_jax_kernel[gough_stewart]": "default: the stylus case (one jvp rule)",
    "test_native.py::test_tangents_equal_the_jax_kernel[delta]": "default: the stylus case (one jvp rule)",
    "test_design.py::test_pareto_front_points_meet_their_limits_and_none_on_the_front_is_dominated":
        "a geometry optimisation per front point (default: "
        "test_k_workspace_objective_keeps_dexterity_and_raises_the_smallest_r_star, the objective of every point)",
    "test_table_placement.py::test_table_run_never_returns_worse_than_its_start":
        "whole placement runs (default: test_reassignment_never_raises_a_cells_sampled_worst, "
        "test_table_step_compiles_once_across_reassignments and the command's end-to-end run in test_optimize_cli)",
    "test_optimize_cli.py::test_nearest_selection_writes_nominals_without_a_table":
        "a second optimiser run (default: test_table_selection_writes_a_certified_table_that_map_reads and the "
        "nearest rule's placement in test_design)",
    "test_native.py::test_derivatives_equal_the_jax_kernel[gough_stewart]":
        "default: test_tangents_equal_the_jax_kernel[stylus] (one jvp rule)",
    "test_native.py::test_derivatives_equal_the_jax_kernel[delta]":
        "default: test_tangents_equal_the_jax_kernel[stylus] (one jvp rule)",
    "test_native.py::test_a_sample_gets_the_same_bits_in_every_batch[stylus-float64]": "default: the float32 case",
    "test_native.py::test_a_sample_gets_the_same_bits_in_every_batch[gough_stewart-float32]":
        "default: the stylus case (the blocking and padding are shared by every mechanism)",
    "test_native.py::test_a_sample_gets_the_same_bits_in_every_batch[delta-float32]":
        "default: the stylus case (the blocking and padding are shared by every mechanism)",
    "test_native.py::test_native_equals_the_jax_kernel[stylus-float64]":
        "default: test_status_codes_equal_the_jax_kernel (float64 values and statuses, every mechanism)",
    "test_native.py::test_native_equals_the_jax_kernel[gough_stewart-float64]":
        "default: test_status_codes_equal_the_jax_kernel (float64 values and statuses, every mechanism)",
    "test_native.py::test_native_equals_the_jax_kernel[delta-float64]":
        "default: test_status_codes_equal_the_jax_kernel (float64 values and statuses, every mechanism)",
    "test_native.py::test_empty_batch_and_zero_iterations[gough_stewart]": "default: the stylus case (shared code)",
    "test_native.py::test_empty_batch_and_zero_iterations[delta]": "default: the stylus case (shared code)",
    "test_native.py::test_a_sample_gets_the_same_bits_in_every_batch[gough_stewart-float64]": "default: the float32 case",
    "test_native.py::test_a_sample_gets_the_same_bits_in_every_batch[delta-float64]": "default: the float32 case",
    "test_tables.py::test_certificate_is_never_below_sampled_plus_ascent[gough_stewart]":
        "default: the delta case (the same generic sub-cell certificate) and the Gough-Stewart Lipschitz bound "
        "on sampled and ascended pairs (test_gough_stewart)",
    "test_protocol.py::test_maps_on_two_devices_match_one":
        "two subprocess maps per mechanism (default: test_maps device-count invariance)",
    "test_kernel.py::test_sharded_matches_unsharded_on_two_devices":
        "a subprocess on two devices (default: test_maps device-count invariance)",
    "test_design.py::test_cli_outputs_load_back":
        "full optimiser runs (default: the dry runs of test_design_mechanisms and the library tests)",
    "test_examples_design.py::test_design_study_runs": "the design example end to end",
    "test_examples_maps.py::test_workspace_map_example": "the map example end to end (default: test_readme)",
    "test_protocol.py::test_map_is_bit_identical_across_chunkings[stylus]":
        "default: test_maps chunk and block invariance and the pinned digests",
    "test_protocol.py::test_map_is_bit_identical_across_chunkings[gough_stewart]":
        "default: the same test on the delta",
    "test_kernel.py::test_gradients_through_the_fast_path_equal_the_generic_ones":
        "default: test_solvers gradients against finite differences",
    "test_kernel.py::test_results_are_bit_identical_whatever_the_batch_and_block[float64]":
        "default: the float32 case",
    "test_kernel.py::test_outer_jit_and_vmap_give_the_same_bits": "default: test_protocol jit and vmap against loops",
    "test_kernel.py::test_soa_kernel_bits_do_not_depend_on_the_block":
        "default: test_results_are_bit_identical_whatever_the_batch_and_block[float32]",
    "test_kernel.py::test_fast_path_matches_a_per_sample_reference[float32]": "default: the float64 case",
    "test_kernel.py::test_row_feasibility_equals_the_closed_form[float32]": "default: the float64 case",
    "test_solvers.py::test_leading_batch_shapes_and_per_sample_nominals": "default: test_protocol names and shapes",
    "test_solvers.py::test_jit_and_vmap_equal_a_per_sample_loop[fixed]": "default: test_protocol jit and vmap",
    "test_solvers.py::test_jit_and_vmap_equal_a_per_sample_loop[newton]": "default: test_protocol jit and vmap",
    "test_solvers.py::test_jit_and_vmap_equal_a_per_sample_loop[closed]": "default: test_protocol jit and vmap",
    "test_design.py::test_placement_step_compiles_once_and_lowers_the_objective":
        "default: test_design_mechanisms placement against the centre",
    "test_theory_mechanisms.py::test_tracking_on_a_chart_mechanism": "default: test_tracking on the stylus",
    "test_protocol.py::test_jacobian_matches_autodiff_and_soa_rows[gough_stewart]":
        "default: test_gough_stewart closed-form Jacobian against autodiff",
    "test_protocol.py::test_jacobian_matches_autodiff_and_soa_rows[delta]":
        "default: test_delta closed-form Jacobian against autodiff",
    "test_protocol.py::test_jit_and_vmap_match_loops[gough_stewart]": "default: test_gough_stewart jit and vmap",
    "test_protocol.py::test_jit_and_vmap_match_loops[delta]": "default: test_delta jit and vmap",
    "test_maps.py::test_device_count_and_chunk_size_invariance":
        "two command-line maps on one and two devices (default: chunk and block invariance, the pinned digests)",
    "test_solvers.py::test_gradients_match_finite_differences":
        "default: gradients against finite differences in test_bounds, test_design and per mechanism",
    "test_design.py::test_training_assignments_bracket_the_nearest_nominal_rule[2]": "placement internals",
    "test_design.py::test_training_assignments_bracket_the_nearest_nominal_rule[4]": "placement internals",
    "test_solvers.py::test_results_follow_the_dtype_of_the_lengths[float32-0.002]": "default: the float64 case",
    "test_design.py::test_placement_is_never_worse_than_the_best_baseline_on_the_selection_set":
        "default: test_design_mechanisms placement against the centre",
    "test_solvers.py::test_fixed_jacobian_converges_near_the_nominal": "default: test_protocol step formula and status",
    "test_kernel.py::test_demo_runs_and_reports_every_solver": "default: test_cli_errors on the demo's arguments",
    "test_kernel.py::test_fast_path_matches_the_generic_path":
        "default: test_fast_path_matches_a_per_sample_reference[float64]",
    "test_examples_core.py::test_quickstart_runs": "default: test_readme runs the same quick example",
    "test_solvers.py::test_bad_samples_get_status_and_leave_the_others_untouched":
        "default: test_protocol bad samples on every mechanism",
    "test_solvers.py::test_fixed_jacobian_one_step_equals_the_formula": "default: test_protocol step formula",
    "test_maps.py::test_contraction_metrics_follow_their_definitions[float32]": "default: the float64 case",
    "test_maps.py::test_native_loop_map_equals_the_jax_loop_map[gough_stewart]":
        "default: the stylus and delta cases and test_native's loop comparison on Gough-Stewart samples",
    "test_kernel.py::test_one_bad_sample_changes_no_other": "default: test_protocol bad samples",
    "test_design.py::test_objective_gradients_match_finite_differences[rho]": "default: the sigma case",
    "test_examples_theory.py::test_reproduce_paper_runs": "default: test_reproduce end to end",
    "test_theory_mechanisms.py::test_reproduce_on_a_chart_mechanism": "default: test_reproduce end to end (stylus)",
    "test_kernel.py::test_infeasible_status_in_blocks_that_mostly_converge":
        "default: test_geometry negative lengths are INFEASIBLE",
    "test_tracking.py::test_track_end_to_end": "default: test_rule_K_keeps_every_step_within_rho_target",
    "test_protocol.py::test_newton_round_trip_and_closed_form[stylus]":
        "default: test_solvers closed form against the inverse kinematics",
    "test_protocol.py::test_jacobian_matches_autodiff_and_soa_rows[stylus]":
        "default: test_geometry analytic Jacobian against autodiff",
    "test_kernel.py::test_row_feasibility_equals_the_closed_form[float64]":
        "default: test_geometry negative lengths are INFEASIBLE",
}


def pytest_collection_modifyitems(config, items):
    found = set()
    for item in items:
        key = item.nodeid.split("tests/", 1)[-1]
        if key in SLOW:
            item.add_marker(pytest.mark.slow)
            found.add(key)
    # A renamed test must not silently drop out of the list: whole files collected must hold it.
    if not any("::" in str(a) for a in config.args):
        files = {item.nodeid.split("tests/", 1)[-1].split("::")[0] for item in items}
        missing = sorted(k for k in set(SLOW) - found if k.split("::")[0] in files)
        if missing:
            raise pytest.UsageError(f"tests/conftest.py SLOW names tests that do not exist: {missing}")


@pytest.fixture
def geometry():
    import hapjax as hj

    return hj.default_geometry()


@pytest.fixture(scope="session")
def stylus():
    """The default stylus in float64 and its default workspace."""
    import jax.numpy as jnp

    import hapjax as hj

    g = hj.default_geometry().astype(jnp.float64)
    return g, g.default_workspace()
