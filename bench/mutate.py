"""Mutation testing of the modules where a silent bug costs users most (issue 16), with cosmic-ray.

    make mutate                      # every module below, then bench/results/mutation.md
    python bench/mutate.py quantities direct      # some of them
    python bench/mutate.py --complement texel     # the rest of a sampled key's seeded sample
    python bench/mutate.py --done OLD/pieces.sqlite pieces   # every mutant an earlier session did not run

Each module gets its own cosmic-ray session, run against only the tests that cover it, in a copy of the
checkout under a scratch folder: cosmic-ray mutates the file on disk, so an interrupted run can never leave
a mutant in your tree, and the bake's subprocesses (the CLI, the worker) see the mutant too. Operators are cut
to a set that makes realistic slips (a sign, an off-by-one comparison, a wrong constant, and/or, a skipped
loop, a swallowed exception); the bit-wise, modulo and shift swaps and the variable replacers, which mostly
make mutants that crash at once, are left out. ``estimate.py`` is mutated only in ``crossing_mask`` (the
predicate every backend shares).

Needs cosmic-ray (``make mutate`` puts it in ``.venv-mutate``; the tests run with the project's ``.venv``).
Keeps the sessions (sqlite) in the scratch folder it prints, and writes the survivors' report to
``bench/results/mutation.md``; docs/mutation.md says what each survivor means.
"""
from __future__ import annotations

import argparse
import ast
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# key -> (module, the tests that cover it (fast and likely killers first: pytest stops at the first
# failure), the function to restrict the mutants to or None)
MODULES = {
    "quantities": ("detp_addon/quantities.py", ["tests/test_quantities.py"], None),
    "write": ("operators/write.py", ["tests/test_write.py", "tests/test_rollback.py", "tests/test_domains.py",
                                     "tests/test_bake_blender.py::test_writer_rolls_back_on_failure",
                                     "tests/test_bake_blender.py::test_bad_inputs_are_refused_and_leave_the_file_unchanged",
                                     "tests/test_lightmap.py::test_exr_round_trip",
                                     "tests/test_lightmap.py::test_failed_bake_leaves_nothing_behind"], None),
    "bake_job": ("operators/bake_job.py", ["tests/test_bake_job.py", "tests/test_rollback.py", "tests/test_write.py",
                                           "tests/test_domains.py",
                                           "tests/test_lightmap.py::test_bake_writes_exr_with_header",
                                           "tests/test_lightmap.py::test_failed_bake_leaves_nothing_behind",
                                           "tests/test_lightmap.py::test_cancelled_bake_removes_the_created_uv_map",
                                           "tests/test_lightmap.py::test_named_uv_map_is_used_and_others_untouched",
                                           "tests/test_bake_blender.py::test_quality_bake_writes_noise_beside_the_result",
                                           "tests/test_bake_blender.py::test_bad_inputs_are_refused_and_leave_the_file_unchanged",
                                           "tests/test_ui.py::test_should_cancel_and_failures_write_nothing"], None),
    "direct": ("detp_addon/direct.py", ["tests/test_direct_sampling.py",
                                        "tests/test_quantities.py::test_each_quantity_of_a_bake_is_its_closed_form",
                                        "tests/test_quantities.py::test_sun_strength_is_the_irradiance_at_any_angle",
                                        "tests/test_direct.py"], None),
    # The bakes that exercise the clipping end to end (the floor by a wall, the concave edge, the thin wall)
    # take ~60 s a surviving mutant: 75 min with them against 3.7 without (measured). Without them four
    # mutants survive that they kill (docs/mutation.md lists them); add them back here for a full run.
    "clipping": ("detp_addon/clipping.py", ["tests/test_clipping.py",
                                            "tests/test_lightmap.py::test_disc_clipping_at_a_wall_matches_the_chord_formula",
                                            "tests/test_direct.py::test_contact_line_vertex_sees_the_light_from_its_own_side"],
                 None),
    # test_estimate's grid-against-brute tests cannot kill a predicate mutant (both sides call crossing_mask)
    # and take 40 s: only its hand-made cases run here.
    "predicate": ("detp_addon/estimate.py", ["tests/test_predicate.py",
                                             "tests/test_estimate.py::test_segment_ending_on_disc_counts_once",
                                             "tests/test_estimate.py::test_predicate_edges"], "crossing_mask"),
    # The modules of issues 23 (real-scene geometry), 24 (bad input) and 27 (denoising) (issue 28).
    "coincident": ("detp_addon/coincident.py", [
        "tests/test_mutants_new.py",
        "tests/test_coincident.py",
        "tests/test_user_scenes_blender.py::test_overlapping_coplanar_slabs_carry_the_energy_cycles_carries"], None),
    "frame": ("detp_addon/frame.py", [
        "tests/test_mutants_new.py",
        "tests/test_far_from_origin.py",
        "tests/test_user_scenes_blender.py::test_a_box_10_km_from_the_origin_bakes_as_at_the_origin"], None),
    "ranges": ("detp_addon/ranges.py", ["tests/test_mutants_new.py", "tests/test_input_validation.py"], None),
    "memory_budget": ("detp_addon/memory_budget.py", [
        "tests/test_mutants_new.py",
        "tests/test_input_validation.py::test_the_lightmap_memory_check_names_the_largest_resolution_that_fits",
        "tests/test_input_validation.py::test_a_vertex_bake_past_the_budget_is_refused_before_the_bake",
        "tests/test_input_validation.py::test_a_lightmap_past_the_budget_is_refused_before_any_work",
        "tests/test_input_validation.py::test_a_16k_lightmap_of_a_floor_is_refused_on_the_command_line"], None),
    "supervise": ("detp_addon/supervise.py", [
        "tests/test_mutants_new.py",
        "tests/test_input_validation.py::test_the_parent_turns_the_childs_end_into_an_exit_code",
        "tests/test_input_validation.py::test_a_refusal_by_the_bake_is_printed_once",
        "tests/test_input_validation.py::test_ctrl_c_is_one_line_cancelled_exit_130_and_nothing_written",
        "tests/test_input_validation.py::test_a_corrupt_file_is_exit_2_from_the_bake",
        "tests/test_input_validation.py::test_fuzzed_blend_files_end_with_a_readme_exit_code"], None),
    "meshdata": ("operators/meshdata.py", [
        "tests/test_mutants_new.py",
        "tests/test_input_validation.py::test_corrupt_mesh_data_is_refused_not_indexed",
        "tests/test_user_scenes_blender.py::test_zero_and_negative_scales_bake_with_the_normals_they_show",
        "tests/test_user_scenes_blender.py::test_a_collapsed_cube_among_the_baked_objects_is_baked_or_named",
        "tests/test_user_scenes_blender.py::test_a_lightmap_of_a_cube_scaled_to_a_point_is_refused_by_name",
        "tests/test_input_validation.py::test_fuzzed_blend_files_end_with_a_readme_exit_code"], None),
    "denoise": ("detp_addon/denoise.py", ["tests/test_mutants_new.py", "tests/test_denoise.py"], None),
    # planes.py: only the plane index's construction (its entry cap per disc, issue 23).
    "planes_index": ("detp_addon/planes.py", ["tests/test_mutants_new.py", "tests/test_planes.py"],
                     ("PlaneIndex.__init__",)),
    # emission.py: the point light as Cycles defines it (sphere, inward emission, soft falloff; issue 23).
    "lights": ("detp_addon/emission.py", [
        "tests/test_mutants_new.py",
        "tests/test_lights_cycles.py",
        "tests/test_user_scenes_blender.py::test_a_point_light_whose_radius_encloses_the_box_matches_cycles",
        "tests/test_direct.py", "tests/test_spot_radius.py"],
        ("SpotEmitter", "PointEmitter", "soft_falloff_irradiance", "soft_disc_points", "soft_sample_factor",
         "soft_falloff_factor")),
    # What landed after that run (issue 28): lightmaps in pieces (issue 24), the surfaces through walls
    # (issue 23: the chords' side rule in the recentring, the strip discs of a column, the disc count the
    # memory check uses), the light portals (issue 26) and coincident_pairs' sound-triangle prefilter. Their
    # own tests first (the likely killers), the survivors' tests last.
    # (test_mutants_new.py's pieces tests by name since the rest's run: the whole file took ~13 s a mutant.)
    "pieces": ("detp_addon/pieces.py", ["tests/test_lightmap_pieces.py"] + [f"tests/test_mutants_new.py::test_{t}" for t in (
        "only_a_denoised_fixed_count_qmc_bake_in_this_process_calibrates_the_noise_over_all_pieces",
        "a_source_without_vertex_indices_takes_each_triangles_corners_as_its_own",
        "the_halo_is_the_denoisers_reach_in_texel_steps_of_a_rotated_uv_map",
        "the_pieces_report_adds_their_timings_and_keeps_each_warning_once",
        "the_noise_factor_over_the_pieces_is_the_ratio_of_their_summed_sums",
        "a_map_in_pieces_reports_its_progress_in_order",
        "the_pieces_shadow_rays_per_disc_are_set_from_every_texel_of_the_maps",
        "the_rows_of_a_piece_with_no_texel_are_empty_in_the_whole_maps_grid",
        "the_noise_calibrations_progress_is_the_first_half_in_order_and_a_zero_denominator_is_no_factor",
        "the_pieces_denoise_record_lists_every_pieces_objects", "a_map_in_pieces_reports_the_texel_spacing_of_one_bake",
        "the_halo_of_automatic_discs_is_their_reach_over_the_texel_spacing",
        "a_denoised_map_in_pieces_reports_its_progress_in_order_over_both_passes",
        "a_map_in_pieces_says_each_texel_warning_once_as_one_bake_does",
        "the_maps_fit_at_once_exactly_up_to_one_pieces_texels", "a_triangle_of_no_world_size_does_not_set_the_halo",
        "the_pieces_log_names_each_pieces_own_rows", "without_texel_terms_the_pieces_expected_error_is_their_largest",
        "a_map_of_dark_texels_in_pieces_has_an_infinite_expected_error",
        "an_adaptive_bake_in_pieces_keeps_its_shadow_rays_setting", "a_sliver_of_no_uv_area_does_not_set_the_halo",
        "a_denoised_map_in_pieces_numbers_its_pieces_and_reports_its_expected_error")], None),
    "through": ("detp_addon/clipping.py", ["tests/test_through_surfaces.py",
                                           "tests/test_clipping.py", "tests/test_mutants_new.py"],
                ("beyond_chords", "recentre", "clip_discs")),
    "strips": ("detp_addon/discs.py", ["tests/test_through_surfaces.py",
                                       "tests/test_spot_radius.py", "tests/test_direct.py", "tests/test_mutants_new.py"],
               ("strip_chords", "disc_count")),
    "portals": ("detp_addon/emission.py", ["tests/test_portals.py", "tests/test_mutants_new.py"],
                ("PortalSet", "_cone_dirs", "_disc_origins", "_PortalSplit", "PortalSunEmitter",
                 "PortalWorldEmitter")),
    "portal_record": ("detp_addon/scene.py", ["tests/test_portals.py", "tests/test_mutants_new.py"], ("Portal",)),
    "coincident_sound": ("detp_addon/coincident.py", ["tests/test_coincident_pairs.py",
                                                      "tests/test_coincident.py", "tests/test_mutants_new.py"], ("_sound", "coincident_pairs")),
    # The texel filter's dense grid code (issue 27) and Blender's OIDN through the compositor (issue 28's last
    # two keys). The texel key runs test_mutants_new.py's denoise section only.
    # (Since the rest's run: the grid filter against the general one first (it killed most of _rows' mutants,
    # 26th of test_denoise: 13 s each), then test_mutants_new.py's texel tests (about a second together); and
    # without test_lightmap_pieces.py, ~10 s a survivor, which killed none of the 12% sample's 43: test_denoise
    # killed all 34.)
    "texel": ("detp_addon/denoise.py", [
        "tests/test_denoise.py::test_the_texel_grid_filter_is_the_general_filter_on_its_neighbours",
        "tests/test_mutants_new.py::test_the_3x3_inverses_by_cofactors_are_inverses",
        "tests/test_mutants_new.py::test_a_texel_plan_of_other_settings_is_not_reused",
        "tests/test_mutants_new.py::test_a_gradient_steeper_than_the_edge_test_is_not_taken_for_an_edge",
        "tests/test_mutants_new.py::test_a_texels_neighbours_on_a_coarser_step_lie_all_round_it"]
        + [f"tests/test_mutants_new.py::test_{t}" for t in (
            "a_texel_plan_is_the_same_for_its_plane_turned_in_space",
            "a_texel_never_takes_a_neighbour_across_a_crease_of_its_island",
            "a_texels_neighbours_take_it_as_theirs_the_first_texel_too",
            "a_texel_never_takes_a_neighbour_of_another_albedo", "a_texel_grid_that_does_not_fit_its_width_is_refused",
            "a_texel_without_4_neighbours_takes_its_step_from_the_median_spacing",
            "the_texel_filters_variance_ratio_is_its_filtered_texels_median",
            "a_texel_never_takes_a_neighbour_across_a_ridge_of_its_island",
            "a_texel_grid_without_4_neighbours_steps_one_texel_to_its_diagonals",
            "a_texels_one_ring_is_its_four_grid_neighbours_both_ways",
            "the_texel_filter_applies_to_one_channel_as_to_each_of_several", "a_texel_grid_naming_a_disc_twice_is_refused",
            "a_texel_plan_is_reused_for_its_own_chords_only",
            "the_spacing_fallback_is_the_median_of_the_known_spacings_only", "each_texel_steps_by_its_own_spacing")]
        + ["tests/test_denoise.py"],
        ("GridFilter", "_sym3_inverse", "TexelPlan", "texel_filter")),
    # oidn: the direct calls of denoise_lightmaps first (seconds), the bakes last.
    "oidn": ("operators/oidn.py", [f"tests/test_oidn_blender.py::test_{t}" for t in (
        "oidn_keeps_the_islands_apart_and_leaves_nothing_behind", "a_dark_lightmap_stays_exactly_dark_beside_a_lit_one",
        "where_oidn_cannot_run_the_lightmaps_get_the_texel_filter", "under_oidn_the_automatic_discs_do_not_overlap",
        "too_few_photons_for_the_texels_bring_the_texel_filter_back", "lightmaps_baked_in_pieces_get_the_texel_filter",
        "a_seam_under_oidn_has_no_step", "an_oidn_lightmap_bake_is_named_and_no_worse_than_undenoised")]
        + [f"tests/test_mutants_new.py::test_{t}" for t in (
            "oidn_is_available_where_this_blender_has_its_denoise_node_and_oidn",
            "oidn_is_not_available_without_each_of_its_parts",
            "the_dilation_ramp_runs_a_gradient_on_across_the_islands_border",
            "the_lightmap_albedo_and_normals_are_what_oidn_is_guided_by",
            "a_compositor_render_that_writes_nothing_or_fails_is_said_as_such",
            "the_compositors_temporary_folder_and_render_result_are_removed",
            "without_the_ramp_the_dilation_extends_each_border_value_and_fills_beyond_with_the_mean",
            "the_dilation_ramp_of_an_island_at_the_maps_far_edge_stops_at_the_edge",
            "a_temporary_folder_that_cannot_be_removed_does_not_hide_the_compositors_answer")],
        None),
    # What the surfaces through walls brought to clipping.py after the through key's run (a vertex on both
    # sides of a surface through it, by its corners' faces; the through discs' limits and chords for the
    # denoiser) and discs.py's corner_offsets (issue 23).
    "through_new": ("detp_addon/clipping.py", ["tests/test_through_surfaces.py", "tests/test_clipping.py",
                                               "tests/test_mutants_new.py", "tests/test_denoise.py"],
                    ("_clip_chunk", "_cut", "_candidates", "through_limits", "through_chords")),
    "corners": ("detp_addon/discs.py", ["tests/test_through_surfaces.py", "tests/test_clipping.py",
                                        "tests/test_mutants_new.py"], ("corner_offsets",)),
    # The functions of cli.py, photons.py, direct.py and bake_job.py that issues 23, 24 and 27 changed (git log
    # -p since d978ad0, the first commit of issue 24; issue 28's last keys): their in-process tests first.
    "cli": ("operators/cli.py", [f"tests/test_input_validation.py::test_{t}" for t in (
        "options_in_range_reach_the_properties_unclamped", "an_option_out_of_range_is_exit_2_with_one_line_and_nothing_written",
        "bad_outputs_and_inputs_are_exit_2_before_the_bake", "an_unwritable_lightmap_folder_is_exit_2_before_the_bake",
        "the_blend_and_the_json_are_written_together_or_not_at_all", "a_corrupt_file_is_exit_2_from_the_bake",
        # (added for the cli key's survivors)
        "the_command_line_saves_after_the_bake_and_says_what_it_saved",
        "a_save_that_fails_after_the_bake_is_exit_1_with_one_line_and_nothing_written",
        "a_files_own_unwritable_lightmap_folder_is_exit_2_before_the_bake",
        "the_output_dir_option_reaches_the_property_as_an_absolute_folder",
        "an_input_that_exists_but_cannot_be_read_is_exit_2_with_the_systems_reason",
        "the_bakes_warnings_are_printed_on_stderr_one_a_line",
        "with_nothing_selected_the_command_line_bakes_every_renderable_mesh_and_nothing_else",
        "the_objects_option_bakes_the_objects_it_names_and_refuses_a_name_the_file_lacks",
        "the_lightmap_folder_is_checked_only_for_a_lightmap_bake_and_only_where_given",
        # (added for the rest's survivor, 2026-12-25: open_mainfile's refusal)
        "a_file_that_starts_as_a_blend_but_blender_cannot_read_is_exit_2_with_its_reason")]
        + ["tests/test_errors.py::test_the_command_line_exit_code_tells_a_bug_from_a_refusal",
           "tests/test_distributed.py::test_command_line_and_preferences_pick_the_cluster",
           "tests/test_mutants_new.py",
           "tests/test_input_validation.py::test_a_refusal_by_the_bake_is_printed_once",
           "tests/test_input_validation.py::test_ctrl_c_is_one_line_cancelled_exit_130_and_nothing_written",
           "tests/test_distributed.py::test_the_command_lines_workers_reach_the_bake_without_a_global"],
        ("integer", "check_options", "_apply_options", "cluster_of", "_error", "_bake_selected", "check_input",
         "_same_file", "check_output", "check_folder", "_temp_beside", "_save", "cmd_bake", "main")),
    # (Since the photons_new run: test_portals.py, whose portal photons take the shadow ray back,
    # _clear_back: it killed that function's three survivors; and test_lights_cycles.py, whose soft-falloff
    # photons leave the scene's box, _box_exit: it killed its survivor. ~20 and ~10 s.)
    "photons_new": ("detp_addon/photons.py", ["tests/test_coincident.py", "tests/test_coincident_pairs.py",
                                              "tests/test_textures.py", "tests/test_mutants_new.py",
                                              "tests/test_portals.py", "tests/test_lights_cycles.py"],
                    ("_CoverTable", "PhotonTracer.coincident_pairs", "PhotonTracer._clear_back",
                     "PhotonTracer._box_exit", "StochasticShadows.intersect_weighted")),
    # (test_spot_radius.py added for the 2026-12-25 run's survivor: the sphere spot's mask divided, not
    # multiplied; it killed it.)
    "direct_new": ("detp_addon/direct.py", ["tests/test_lights_cycles.py", "tests/test_direct_sampling.py",
                                            "tests/test_direct.py", "tests/test_textures.py", "tests/test_mutants_new.py",
                                            "tests/test_spot_radius.py"],
                   ("_round_light_samples", "_visible_from")),
    "bake_job_new": ("operators/bake_job.py", ["tests/test_bake_job.py", "tests/test_mutants_new.py",
                                               "tests/test_oidn_blender.py", "tests/test_lightmap_pieces.py",
                                               # (added for the 30% sample's survivors 67 and 236)
                                               "tests/test_distributed.py::test_command_line_and_preferences_pick_the_cluster",
                                               "tests/test_lightmap.py::test_failed_bake_leaves_nothing_behind",
                                               "tests/test_lightmap.py::test_cancelled_bake_removes_the_created_uv_map",
                                               # (added for the 2026-12-25 rest's survivors: the early check)
                                               "tests/test_input_validation.py::test_a_lightmap_past_the_budget_is_refused_before_any_work",
                                               "tests/test_input_validation.py::test_a_lightmap_sized_by_texels_per_metre_is_checked_at_its_own_size_not_the_resolution_field"],
                     ("cluster_from", "settings_from", "engine_denoise", "cache_mb_for", "check_props",
                      "_prepare_images", "texel_progress", "_radius_rule", "_oidn")),
    # Issue 26's set-up kept for a scene's next bake (memo.cached, its keys in bake.py, discs.unique_rows).
    "setup_cache": ("detp_addon/memo.py", ["tests/test_setup_cache.py", "tests/test_memo.py"],
                    ("cached", "_arrays_in", "_copied", "_is_record")),
    "setup_keys": ("detp_addon/bake.py", ["tests/test_setup_cache.py", "tests/test_leaks.py"],
                   ("_discs_of", "setup_key", "stage_coverage", "stage_clip")),
    "unique_rows": ("detp_addon/discs.py", ["tests/test_setup_cache.py"], ("unique_rows",)),
    # Issue 23's end faces: a crossing past a segment's end counts only for a disc whose plane holds the face
    # it ended on (the predicate every CPU path shares).
    "end_faces": ("detp_addon/predicate.py", ["tests/test_end_face.py", "tests/test_predicate.py",
                                              "tests/test_coincident.py"], ("face_table", "on_face", "crossing_mask")),
    # The vertex (mesh) filter: its gathers and ring growth, rewritten for issue 26's small bake.
    "mesh_filter": ("detp_addon/denoise.py", ["tests/test_denoise.py", "tests/test_mutants_new.py"],
                    ("_Gather", "_grow", "_dense_keys", "_core", "_finish", "mesh_filter", "_local_linear",
                     "MeshPlan", "_rings", "_merge_rows", "_pair_geometry", "_mesh_context")),
    # Issue 23's line discs cut where their direct light steps along the line (a sun's shadow edge crossing it).
    "line_steps": ("detp_addon/bake.py", ["tests/test_through_surfaces.py"], ("stage_line_steps",)),
}
ORDER = ["quantities", "predicate", "direct", "write", "bake_job", "clipping",
         "ranges", "memory_budget", "supervise", "frame", "coincident", "meshdata", "planes_index", "lights",
         "denoise", "pieces", "through", "strips", "portals", "portal_record", "coincident_sound",
         "texel", "oidn", "through_new", "corners", "cli", "photons_new", "direct_new", "bake_job_new",
         "setup_cache", "setup_keys", "unique_rows", "mesh_filter", "end_faces", "line_steps"]
# Constants are mutated (+1 / -1, cosmic-ray's NumberReplacer) in the quantities and the predicate only.
# Elsewhere they are mostly array indices, axes, shapes and tolerances (NumberReplacer alone made 144 of
# direct.py's 305 mutants and 152 of clipping.py's 353, most of them crashing at once); leaving them out
# keeps the whole run to about an hour on 2 shared cores.
NUMBERS = {"quantities", "predicate"}
# Modules with too many mutants for a run of minutes: a fixed random share of them (seeded, so a rerun draws
# the same ones; the report says so). coincident.py has 400, denoise.py 368, the point light's code 176,
# the plane index's construction 115, the texel filter's grid code 356, oidn.py 131: 5 to 25 s a mutant on 2
# shared cores (oidn.py: ~5 s, its tests denoise a 64 x 64 map).
SAMPLE = {"coincident": 0.25, "denoise": 0.06, "lights": 0.15, "planes_index": 0.15,
          "pieces": 0.15, "through": 0.35, "portals": 0.12, "coincident_sound": 0.3,
          "texel": 0.12, "oidn": 0.5}
SAMPLE_SEED = 28

# Skip every mutant but the survivors of an earlier session of the same module (the same source: a mutant is
# its operator and occurrence), to count what tests added since kill.
_RERUN_CODE = """
import sqlite3, sys
from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import WorkResult, WorkerOutcome
db, old = sys.argv[1], sys.argv[2]
con = sqlite3.connect(old)
keep = set(con.execute("SELECT m.operator_name, m.occurrence FROM mutation_specs m JOIN work_results r "
                       "ON m.job_id = r.job_id WHERE r.test_outcome = 'SURVIVED'").fetchall())
con.close()
with use_db(db) as w:
    drop = [item.job_id for item in w.pending_work_items
            if any((m.operator_name, m.occurrence) not in keep for m in item.mutations)]
    if drop:
        w.set_multiple_results(drop, WorkResult(output="Filtered: not a survivor of " + old,
                                                worker_outcome=WorkerOutcome.SKIPPED))
"""

_SAMPLE_CODE = """
import random, sys
from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import WorkResult, WorkerOutcome
db, share, seed, invert = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
with use_db(db) as w:
    # Drawn over the mutants' names (operator, occurrence), not their job ids (new at each init).
    items = sorted(w.pending_work_items, key=lambda it: [(m.operator_name, m.occurrence) for m in it.mutations])
    keep = set(random.Random(seed).sample(range(len(items)), round(share * len(items))))
    # invert: the complement of that draw (the mutants an earlier run of the same sample left out)
    drop = [it.job_id for k, it in enumerate(items) if (k in keep) == invert]
    if drop:
        w.set_multiple_results(drop, WorkResult(
            output="Filtered: " + ("in the sample (run before)" if invert else "not in the sample"),
            worker_outcome=WorkerOutcome.SKIPPED))
"""

# Skip every mutant an earlier session already ran (any key on the same module): the complement of what was
# run, so no mutant runs twice. A mutant is matched by its code, not by its occurrence number (which shifts
# when the module changed since): its operator, the text of its first line, its column from that line's
# indent and the text it replaces, each taken from the source that session mutated (its own copy,
# SESSION_DIR/KEY/detp_bake/MODULE). Identical mutants (the same code twice) are matched as a multiset.
_DONE_CODE = """
import collections, os, sqlite3, sys
from cosmic_ray.work_db import use_db
from cosmic_ray.work_item import WorkResult, WorkerOutcome
db, module, src = sys.argv[1], sys.argv[2], sys.argv[3]
def sig(lines, op, r0, c0, r1, c1):
    line = lines[r0 - 1]
    indent = len(line) - len(line.lstrip())
    span = [lines[r - 1] for r in range(r0, r1 + 1)]
    span[-1] = span[-1][:c1] if r1 > r0 else span[-1][c0:c1]
    if r1 > r0:
        span[0] = span[0][c0:]
    return (op, line.strip(), c0 - indent, "\\n".join(x.strip() for x in span))
done = collections.Counter()
for old in sys.argv[4:]:
    key = os.path.splitext(os.path.basename(old))[0]
    con = sqlite3.connect(old)
    rows = con.execute("SELECT m.operator_name, m.start_pos_row, m.start_pos_col, m.end_pos_row, m.end_pos_col "
                       "FROM mutation_specs m JOIN work_results r ON m.job_id = r.job_id "
                       "WHERE m.module_path = ? AND r.worker_outcome != 'SKIPPED'", (module,)).fetchall()
    con.close()
    if not rows:  # (a session of another module)
        continue
    old_src = os.path.join(os.path.dirname(old), key, "detp_bake", module)
    if not os.path.exists(old_src):
        raise SystemExit(f"{old}: no copy of {module} beside it ({old_src}): cannot tell its mutants")
    lines = open(old_src).read().splitlines()
    done.update(sig(lines, *row) for row in rows)
    print(f"   {old}: {len(rows)} mutants of {module} run there", flush=True)
lines = open(src).read().splitlines()
with use_db(db) as w:
    drop = []
    for it in sorted(w.pending_work_items, key=lambda it: [(m.operator_name, m.occurrence) for m in it.mutations]):
        m = it.mutations[0]
        s = sig(lines, m.operator_name, m.start_pos[0], m.start_pos[1], m.end_pos[0], m.end_pos[1])
        if done[s] > 0:
            done[s] -= 1
            drop.append(it.job_id)
    if drop:
        w.set_multiple_results(drop, WorkResult(output="Filtered: run in an earlier session",
                                                worker_outcome=WorkerOutcome.SKIPPED))
    left = sum(done.values())
    print(f"   {len(drop)} of them found among this key's (skipped); {left} not (other functions, or code "
          "changed since)", flush=True)
"""

KEEP = [
    r"ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|Pow_Mul|Mul_Pow)",
    r"ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Lt_Gt|Gt_Lt|LtE_GtE|GtE_LtE|Eq_NotEq|NotEq_Eq"
    r"|Is_IsNot|IsNot_Is)",
    r"ReplaceUnaryOperator_(USub_UAdd|Delete_USub|Delete_Not)",
    r"AddNot", r"ReplaceTrueWithFalse", r"ReplaceFalseWithTrue", r"ReplaceAndWithOr", r"ReplaceOrWithAnd",
    r"NumberReplacer", r"ZeroIterationForLoop", r"ExceptionReplacer", r"ReplaceBreakWithContinue",
]


def function_lines(path, names):
    """The line range(s) "a-b" of the bodies (less their docstrings) of the functions or classes ``names``
    (one name, or a tuple of them; "Class.method" for a method) in the module at ``path``."""
    tree = ast.parse(open(path).read())
    out = []
    for name in (names,) if isinstance(names, str) else names:
        outer, _, inner = name.rpartition(".")
        scope = tree
        if outer:
            scope = next((n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == outer), None)
        node = next((n for n in ast.walk(scope) if isinstance(n, (ast.FunctionDef, ast.ClassDef))
                     and n.name == inner), None) if scope is not None else None
        if node is None:
            raise SystemExit(f"{path}: no function or class {name}")
        out.append(f"{node.body[0].end_lineno + 1 if ast.get_docstring(node) else node.lineno}-{node.end_lineno}")
    return out if not isinstance(names, str) else out[0]


def copy_tree(dst):
    """The checkout as it is now (tracked and untracked files git does not ignore) into dst/detp_bake."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    pkg = os.path.join(dst, "detp_bake")
    for f in filter(None, files):
        src = os.path.join(ROOT, f)
        if os.path.isfile(src) and not os.path.islink(src):
            os.makedirs(os.path.dirname(os.path.join(pkg, f)), exist_ok=True)
            shutil.copy2(src, os.path.join(pkg, f))
    return pkg


def config(path, module, tests, lines, timeout, numbers=True, python=sys.executable):
    keep = "|".join(f"(?:{k})" for k in KEEP if numbers or k != "NumberReplacer")
    cmd = f"{python} -m pytest -x -q -p no:cacheprovider {' '.join(tests)}"
    text = f"""\
    [cosmic-ray]
    module-path = "{module}"
    timeout = {timeout}
    excluded-modules = []
    test-command = "{cmd}"

    [cosmic-ray.distributor]
    name = "local"

    [cosmic-ray.filters.operators-filter]
    exclude-operators = ['core/(?!(?:{keep})$)']
    """
    if lines:
        text += f"""
    [cosmic-ray.filters.line-filter.lines]
    "{module}" = [{", ".join(f'"{x}"' for x in ([lines] if isinstance(lines, str) else lines))}]
    """
    open(path, "w").write(textwrap.dedent(text))


def survivors(db):
    con = sqlite3.connect(db)
    rows = con.execute(
        "SELECT m.module_path, m.operator_name, m.start_pos_row, r.test_outcome, r.worker_outcome, r.diff "
        "FROM mutation_specs m LEFT JOIN work_results r ON m.job_id = r.job_id").fetchall()
    con.close()
    # (module, operator, line, 'killed' / 'survived' / 'incompetent' / None, worker outcome, diff); skipped
    # mutants (filtered out) are dropped.
    norm = [(m, op, row, (t or "").lower() or None, (w or "").lower(), d) for m, op, row, t, w, d in rows]
    return [r for r in norm if r[4] != "skipped"]


def pending(db):
    """The mutants of a session not yet run or filtered out."""
    con = sqlite3.connect(db)
    n = con.execute("SELECT count(*) FROM work_items WHERE job_id NOT IN (SELECT job_id FROM work_results)"
                    ).fetchone()[0]
    con.close()
    return n


def run_module(key, work, cr, timeout, python, rerun=None, complement=False, done=(), share=None,
               count_only=False):
    """One cosmic-ray session of ``key``. The mutants run: the survivors of ``rerun``'s session; or the key's
    seeded SAMPLE (its complement with ``complement``), less every mutant a session in ``done`` ran, then a
    seeded ``share`` of what is left. Returns (rows, seconds, lines, (mutants of the key, how chosen))."""
    module, tests, func = MODULES[key]
    pkg = copy_tree(os.path.join(work, key))
    cfg = os.path.join(work, f"{key}.toml")
    db = os.path.join(work, f"{key}.sqlite")
    lines = function_lines(os.path.join(pkg, module), func) if func else None
    config(cfg, module, tests, lines, timeout, key in NUMBERS, python)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.path.dirname(pkg)  # the copy's folder is named detp_bake: the tests import it
    t = time.perf_counter()

    def sh(*args):
        subprocess.run(args, cwd=pkg, env=env, check=True)
    if os.path.exists(db):
        os.remove(db)
    sh(os.path.join(cr, "cosmic-ray"), "init", cfg, db)
    sh(os.path.join(cr, "cr-filter-operators"), db, cfg)
    if lines:
        sh(os.path.join(cr, "cr-filter-lines"), "--config", cfg, db)
    population = pending(db)
    how = []
    if rerun:
        sh(os.path.join(cr, "python"), "-c", _RERUN_CODE, db, os.path.join(rerun, f"{key}.sqlite"))
        how.append("the survivors of an earlier session")
    else:
        if key in SAMPLE and (complement or not (done or share)):
            sh(os.path.join(cr, "python"), "-c", _SAMPLE_CODE, db, str(SAMPLE[key]), str(SAMPLE_SEED),
               "1" if complement else "0")
            how.append(f"the rest of a {SAMPLE[key]:.0%} sample" if complement else f"a {SAMPLE[key]:.0%} sample")
        if done:
            sh(os.path.join(cr, "python"), "-c", _DONE_CODE, db, module, os.path.join(pkg, module), *done)
            how.append("those not run before")
        if share:
            n = pending(db)
            sh(os.path.join(cr, "python"), "-c", _SAMPLE_CODE, db, str(share), str(SAMPLE_SEED), "0")
            how.append(f"{pending(db)} drawn of those {n}")
    print(f"   {pending(db)} of {population} mutants to run ({'; '.join(how) or 'all'})", flush=True)
    if count_only:
        return [], None, lines, (population, "; ".join(how))
    sh(os.path.join(cr, "cosmic-ray"), "baseline", cfg)
    sh(os.path.join(cr, "cosmic-ray"), "exec", cfg, db)
    return survivors(db), time.perf_counter() - t, lines, (population, "; ".join(how))


END_OF_REPORT = "<!-- end of make mutate's report: what follows is kept when it is rewritten -->"


def _generated(path):
    """The generated part of an earlier report: its table's rows (label -> row) in order, its ungrouped
    survivors (the sessions before the groups) and its survivors grouped by row label."""
    rows, loose, groups = {}, "", {}
    if not os.path.exists(path):
        return rows, loose, groups
    text = open(path).read()
    text = text[:text.index(END_OF_REPORT)] if END_OF_REPORT in text else ""
    head, _, surv = text.partition("\n## Survivors\n")
    for ln in head.splitlines():
        if ln.startswith("| ") and not ln.startswith("| module |") and not ln.startswith("| --- "):
            rows[ln.split(" | ")[0][2:]] = ln
    parts = surv.split("\n#### ")
    loose = parts[0].strip()
    loose = "" if loose == "None." else loose
    for part in parts[1:]:
        label, _, body = part.partition("\n")
        groups[label.strip()] = body.strip()
    return rows, loose, groups


def report(results, path):
    """Write the report: this run's rows and survivors, and every earlier row of the report that this run
    did not replace (a row is replaced by one of the same label: the same key, lines and choice of
    mutants), with its survivors."""
    out = ["# Mutation testing (cosmic-ray): survivors", "",
           "Written by `make mutate` (bench/mutate.py). Each module's mutants ran against only the tests that",
           "cover it; a mutant is *killed* when one of them fails (or it times out), *survived* when all pass.",
           "Each survivor below is either killed by a test added since (say which) or argued equivalent in",
           "docs/mutation.md. A run keeps the rows of the earlier ones it does not replace; the label says which",
           "mutants ran (a sample, the rest of one, those not run before) out of how many the key has.", "",
           "| module | tests | mutants | killed | survived | incompetent or not run | minutes |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    rows, loose, groups = _generated(path)
    for key, res in results.items():
        rws, secs, lines = res[:3]
        population, how = res[3] if len(res) > 3 else (None, "")
        module, tests, _ = MODULES[key]
        killed = sum(r[3] == "killed" for r in rws)
        surv = [r for r in rws if r[3] == "survived"]
        other = len(rws) - killed - len(surv)
        where = f"{module}" + (f" lines {lines if isinstance(lines, str) else ', '.join(lines)}" if lines else "")
        mins = f"{secs / 60:.1f}" if secs is not None else "-"
        if how:  # which mutants ran, of how many the key has
            where += f" ({how}" + (f"; of {population})" if population is not None else ")")
        elif key in SAMPLE and population is None:  # a report from old sessions
            where += f" (a {SAMPLE[key]:.0%} sample)"
        rows.pop(where, None)
        rows[where] = f"| {where} | {len(tests)} | {len(rws)} | {killed} | {len(surv)} | {other} | {mins} |"
        detail = []
        for r in sorted(surv, key=lambda r: r[2]):
            diff = "\n".join(ln for ln in (r[5] or "").splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---"))
            detail.append(f"### {module}:{r[2]} {r[1].split('/')[-1]}\n\n```diff\n{diff}\n```\n")
        groups.pop(where, None)
        groups[where] = "\n".join(detail).strip() or "None survived."
    out += list(rows.values())
    body = ([loose, ""] if loose else []) + [f"#### {label}\n\n{text}\n" for label, text in groups.items()]
    out += ["", "## Survivors", ""] + (body or ["None."])
    # What follows the generated part (the hand-written sections: each survivor's fate, hand-made mutants,
    # other sessions) is kept.
    kept = ""
    if os.path.exists(path):
        text = open(path).read()
        if END_OF_REPORT in text:
            kept = text[text.index(END_OF_REPORT) + len(END_OF_REPORT):]
    open(path, "w").write("\n".join(out) + "\n\n" + END_OF_REPORT + kept)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("modules", nargs="*", help=f"some of {', '.join(ORDER)} (default: all)")
    ap.add_argument("--cosmic-ray-bin", default=os.path.join(ROOT, ".venv-mutate", "bin"))
    ap.add_argument("--python", default=os.path.join(ROOT, ".venv", "bin", "python"),
                    help="the project's Python (with bpy, numpy, pytest) that runs the tests")
    ap.add_argument("--timeout", type=float, default=90.0, help="seconds per mutant before it counts as killed")
    ap.add_argument("--report", default=os.path.join(ROOT, "bench", "results", "mutation.md"))
    ap.add_argument("--work", default=None, help="scratch folder (default: a new one under the temp folder)")
    ap.add_argument("--rerun-survivors", metavar="WORK", default=None,
                    help="run only the survivors of the sessions in this earlier scratch folder (WORK/KEY.sqlite)")
    ap.add_argument("--complement", action="store_true",
                    help="for a sampled key, run the mutants its seeded SAMPLE leaves out (an earlier sample's "
                         "rest, exact while the module is the one that sample was drawn from)")
    ap.add_argument("--done", nargs="+", metavar="SESSION.sqlite", default=(),
                    help="skip every mutant these earlier sessions ran (any key on the same module; matched by "
                         "code, so a module changed since loses none): without --complement, every other "
                         "mutant of the key runs, not its sample")
    ap.add_argument("--share", type=float, default=None,
                    help="of the mutants left after --done or --complement, a seeded share (SAMPLE_SEED)")
    ap.add_argument("--count-only", action="store_true",
                    help="only say how many mutants each key has and how many would run; no run, no report")
    ap.add_argument("--from-sessions", nargs="+", metavar="KEY=SESSION.sqlite[:MINUTES]",
                    help="write the report from sessions already run (no mutation run)")
    a = ap.parse_args()
    if a.from_sessions:
        results = {}
        for item in a.from_sessions:
            key, path = item.split("=", 1)
            path, _, mins = path.partition(":")
            module, _, func = MODULES[key]
            lines = None
            if func:  # the line range the session was filtered to, from its own copy of the module
                lines = function_lines(os.path.join(os.path.dirname(path), key, "detp_bake", module), func)
            results[key] = (survivors(path), float(mins) * 60 if mins else None, lines)
        report(results, a.report)
        print(f"report: {a.report}")
        return
    if not os.path.exists(os.path.join(a.cosmic_ray_bin, "cosmic-ray")):
        raise SystemExit(f"cosmic-ray not found in {a.cosmic_ray_bin}: run 'make mutate' (it installs it)")
    bad = [m for m in a.modules if m not in MODULES]
    if bad:
        raise SystemExit(f"unknown module(s) {', '.join(bad)}; expected some of {', '.join(ORDER)}")
    work = a.work or tempfile.mkdtemp(prefix="detp_mutate_")
    os.makedirs(work, exist_ok=True)
    results = {}
    for key in a.modules or ORDER:
        print(f"== {key}: {MODULES[key][0]}", flush=True)
        results[key] = run_module(key, work, a.cosmic_ray_bin, a.timeout, a.python, a.rerun_survivors,
                                  a.complement, [os.path.abspath(d) for d in a.done], a.share, a.count_only)
        if a.count_only:
            continue
        report(results, a.report)
        rows = results[key][0]
        print(f"   {sum(r[3] == 'survived' for r in rows)} of {len(rows)} survived, "
              f"{results[key][1] / 60:.1f} min", flush=True)
    print(("" if a.count_only else f"report: {a.report}; ") + f"sessions in {work}")


if __name__ == "__main__":
    main()
