"""Mutation testing of the modules where a silent bug costs users most (issue 16), with cosmic-ray.

    make mutate                      # every module below, then bench/results/mutation.md
    python bench/mutate.py quantities direct      # some of them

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
    "pieces": ("detp_addon/pieces.py", ["tests/test_lightmap_pieces.py", "tests/test_mutants_new.py"], None),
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
    "texel": ("detp_addon/denoise.py", [
        "tests/test_denoise.py",
        "tests/test_mutants_new.py::test_the_3x3_inverses_by_cofactors_are_inverses",
        "tests/test_mutants_new.py::test_a_texel_plan_of_other_settings_is_not_reused",
        "tests/test_mutants_new.py::test_a_gradient_steeper_than_the_edge_test_is_not_taken_for_an_edge",
        "tests/test_mutants_new.py::test_a_texels_neighbours_on_a_coarser_step_lie_all_round_it",
        "tests/test_lightmap_pieces.py"] + [f"tests/test_mutants_new.py::test_{t}" for t in (
            "a_texel_plan_is_the_same_for_its_plane_turned_in_space",
            "a_texel_never_takes_a_neighbour_across_a_crease_of_its_island",
            "a_texels_neighbours_take_it_as_theirs_the_first_texel_too",
            "a_texel_never_takes_a_neighbour_of_another_albedo", "a_texel_grid_that_does_not_fit_its_width_is_refused",
            "a_texel_without_4_neighbours_takes_its_step_from_the_median_spacing",
            "the_texel_filters_variance_ratio_is_its_filtered_texels_median")],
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
            "the_compositors_temporary_folder_and_render_result_are_removed")],
        None),
}
ORDER = ["quantities", "predicate", "direct", "write", "bake_job", "clipping",
         "ranges", "memory_budget", "supervise", "frame", "coincident", "meshdata", "planes_index", "lights",
         "denoise", "pieces", "through", "strips", "portals", "portal_record", "coincident_sound",
         "texel", "oidn"]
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
db, share, seed = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
with use_db(db) as w:
    # Drawn over the mutants' names (operator, occurrence), not their job ids (new at each init).
    items = sorted(w.pending_work_items, key=lambda it: [(m.operator_name, m.occurrence) for m in it.mutations])
    keep = set(random.Random(seed).sample(range(len(items)), round(share * len(items))))
    drop = [it.job_id for k, it in enumerate(items) if k not in keep]
    if drop:
        w.set_multiple_results(drop, WorkResult(output="Filtered: not in the sample",
                                                worker_outcome=WorkerOutcome.SKIPPED))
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


def run_module(key, work, cr, timeout, python, rerun=None):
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
    if rerun:
        sh(os.path.join(cr, "python"), "-c", _RERUN_CODE, db, os.path.join(rerun, f"{key}.sqlite"))
    elif key in SAMPLE:
        sh(os.path.join(cr, "python"), "-c", _SAMPLE_CODE, db, str(SAMPLE[key]), str(SAMPLE_SEED))
    sh(os.path.join(cr, "cosmic-ray"), "baseline", cfg)
    sh(os.path.join(cr, "cosmic-ray"), "exec", cfg, db)
    return survivors(db), time.perf_counter() - t, lines


END_OF_REPORT = "<!-- end of make mutate's report: what follows is kept when it is rewritten -->"


def report(results, path):
    out = ["# Mutation testing (cosmic-ray): survivors", "",
           "Written by `make mutate` (bench/mutate.py). Each module's mutants ran against only the tests that",
           "cover it; a mutant is *killed* when one of them fails (or it times out), *survived* when all pass.",
           "Each survivor below is either killed by a test added since (say which) or argued equivalent in",
           "docs/mutation.md.", "",
           "| module | tests | mutants | killed | survived | incompetent or not run | minutes |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    detail = []
    for key, (rows, secs, lines) in results.items():
        module, tests, _ = MODULES[key]
        killed = sum(r[3] == "killed" for r in rows)
        surv = [r for r in rows if r[3] == "survived"]
        other = len(rows) - killed - len(surv)
        where = f"{module}" + (f" lines {lines if isinstance(lines, str) else ', '.join(lines)}" if lines else "")
        mins = f"{secs / 60:.1f}" if secs is not None else "-"
        if key in SAMPLE:
            where += f" (a {SAMPLE[key]:.0%} sample)"
        out.append(f"| {where} | {len(tests)} | {len(rows)} | {killed} | {len(surv)} | {other} | {mins} |")
        for r in sorted(surv, key=lambda r: r[2]):
            diff = "\n".join(ln for ln in (r[5] or "").splitlines() if ln[:1] in "+-" and ln[:3] not in ("+++", "---"))
            detail.append(f"### {module}:{r[2]} {r[1].split('/')[-1]}\n\n```diff\n{diff}\n```\n")
    out += ["", "## Survivors", ""] + (detail or ["None."])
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
        results[key] = run_module(key, work, a.cosmic_ray_bin, a.timeout, a.python, a.rerun_survivors)
        report(results, a.report)
        rows = results[key][0]
        print(f"   {sum(r[3] == 'survived' for r in rows)} of {len(rows)} survived, "
              f"{results[key][1] / 60:.1f} min", flush=True)
    print(f"report: {a.report}; sessions in {work}")


if __name__ == "__main__":
    main()
