#!/usr/bin/env python3
"""Speed against error of chosen turntable angles (`choose_angles`) against a fixed grid.

For each material: one dense angle (all 170 pairs at 40°) and the 5 selected pairs at sparse
angles, either chosen round by round (4 per round) or on a uniform grid over 0–150° with as many
angles. Every pipeline shares its dense, Spectralon, PCA and selection stages (and the active
ones their earlier rounds) through the store, so each point adds only what it measures.

    pipelines/scripts/angle_curve.py [--materials a,b] [--rounds 4,5,6,7] [--store DIR] [--no-noise]

prints a Markdown table: sparse angles, acquisition hours, speed-up against a 31-angle dense
capture (its hours estimated from the dense angle's), and the truth errors of the final BRRDF
(`brrdf`: off the highlight, and over every bin; off the highlight pair by pair, the median and
the worst pair) and of the reconstruction. `--write-pipeline`
writes pipelines/active.toml (7 rounds, fluorescent yellow) from the same template. The plans
get the PCA basis (`--no-noise`: not), so they model the reconstruction's noise in the table's
bins and put second slices where it pays once every bin holds one.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

HEADER = """# Active acquisition (README "Choosing the angles"): one dense angle, then rounds that choose
# where to measure the selected pairs next from what has been measured so far, and stop when the
# predicted error of the BRRDF's θ_d bins (interpolation across angles, and with the basis the
# reconstruction's noise) meets the target. Every round is cached: a rerun re-acquires nothing.
# Written by pipelines/scripts/angle_curve.py --write-pipeline.

[pipeline]
name = "active"
description = "Actively steered acquisition of {material}: 170 pairs at 1 angle, 5 pairs at angles chosen round by round"
"""

# Every pair at some angles, merged and calibrated as `pipelines/dense.toml` does: the one dense
# angle of every pipeline here, and the dense 31-angle reference of `--vs-dense`.
# How pipelines/active_pairs.toml's header differs from active.toml's.
HEADER_PAIRS = (
    "# where to measure the selected pairs next from what has been measured so far, and stop when the\n",
    "# where to measure next, and which of the %d ranked pairs at each angle (%s per angle on average,\n"
    "# spent where the reconstruction's predicted noise falls most; README \"Pairs per angle\"),\n"
    "# from what has been measured so far, and stop when the\n",
)

DENSE_CAPTURE = """
[stage.{name}]
kind = "capture"
device = "virtual"
material = "{material}"
angles_deg = [{angles}]
pairs = "all"
exposure = "auto"
dark_frames = "per_session"
width = 128
height = 128
seed = 1
"""

DENSE_MERGE = """
[stage.{name}]
kind = "hdr_merge"
inputs = {{ capture = "{capture}" }}
method = "noise_optimal"
dark = "fitted"
"""

DENSE_CALIBRATE = """
[stage.{name}]
kind = "calibrate"
inputs = {{ radiance = "{radiance}", reference = "spectralon_merged" }}
crosstalk_correction = true
"""

SPECTRALON = """
[stage.spectralon]
kind = "capture"
device = "virtual"
material = "spectralon"
angles_deg = [10.0]
pairs = "all"
dark_frames = "per_session"
width = 128
height = 128
seed = 2
"""

SPECTRALON_MERGE = """
[stage.spectralon_merged]
kind = "hdr_merge"
inputs = {{ capture = "spectralon" }}
"""

BASIS_AND_SELECTION = """
[stage.basis]
kind = "pca"
inputs = {{ samples = "calibrated" }}
components = "auto"
saturated = false

[stage.select]
kind = "select_pairs"
inputs = {{ basis = "basis" }}
pairs = 5
method = "greedy_cond"
"""

COMMON = (
    DENSE_CAPTURE.replace("{name}", "dense").replace("{angles}", "40.0")
    + SPECTRALON
    + DENSE_MERGE.replace("{name}", "merged").replace("{capture}", "dense")
    + SPECTRALON_MERGE
    + DENSE_CALIBRATE.replace("{name}", "calibrated").replace("{radiance}", "merged")
    + BASIS_AND_SELECTION
)

SPARSE = """
[stage.{name}]
kind = "capture"
inputs = {{ pairs = "select"{angles_input} }}
device = "virtual"
material = "{material}"{angles_param}
dark_frames = "per_session"
width = 128
height = 128
seed = {seed}

[stage.{name}_merged]
kind = "hdr_merge"
inputs = {{ capture = "{name}" }}

[stage.{name}_calibrated]
kind = "calibrate"
inputs = {{ radiance = "{name}_merged", reference = "spectralon_merged" }}
"""

PLAN = """
[stage.plan{r}]
kind = "choose_angles"
inputs = {{ dense = "calibrated", pairs = "select"{measured}{basis} }}
{settings}
"""

# The dense 31-angle capture of `pipelines/dense.toml`, for `--vs-dense`: the final BRRDF is then
# also compared with the dense capture's (resample's `reference` input, `*_vs_reference`).
DENSE31 = (
    DENSE_CAPTURE.replace("{name}", "dense31")
    + DENSE_MERGE.replace("{name}", "dense31_merged").replace("{capture}", "dense31")
    + DENSE_CALIBRATE.replace("{name}", "dense31_calibrated").replace("{radiance}", "dense31_merged")
    + """
[stage.dense31_brrdf]
kind = "resample"
inputs = {{ samples = "dense31_calibrated" }}
bins = 32
parameterization = "rusinkiewicz"
"""
)
VS_DENSE = [False]

TAIL = """
[stage.reconstructed]
kind = "reconstruct"
inputs = {{ basis = "basis", dense = "calibrated", sparse = "{sparse}" }}
regularization = "truncated_svd"
rcond = 1e-3
speedup_against_angles = 31

[stage.brrdf]
kind = "resample"
inputs = {{ samples = "reconstructed"{reference} }}
bins = 32
parameterization = "rusinkiewicz"
highlight = "auto"
"""


PLAN_BASIS = [', basis = "basis"']
PLAN_SETTINGS = {"range_deg": "[0.0, 150.0]", "per_round": "4", "min_gap_deg": "2.5", "target_rel_rmse": "0.0019"}


def active(material, rounds):
    text = HEADER.format(material=material) + COMMON.format(material=material)
    for r in range(1, rounds + 1):
        measured = "" if r == 1 else ', measured = "%s"' % ("sparse1_calibrated" if r == 2 else "joined%d" % (r - 1))
        settings = "\n".join("%s = %s" % kv for kv in PLAN_SETTINGS.items())
        text += PLAN.format(r=r, measured=measured, settings=settings, basis=PLAN_BASIS[0])
        text += SPARSE.format(
            name="sparse%d" % r, material=material, seed=r + 2, angles_input=', angles = "plan%d"' % r, angles_param=""
        )
        if r >= 2:
            previous = "sparse1_calibrated" if r == 2 else "joined%d" % (r - 1)
            text += '\n[stage.joined%d]\nkind = "concat_samples"\ninputs = { a = "%s", b = "sparse%d_calibrated" }\n' % (
                r,
                previous,
                r,
            )
    last = "sparse1_calibrated" if rounds == 1 else "joined%d" % rounds
    return text + tail(material, last)


def tail(material, sparse):
    """Reconstruction and resampling, with the dense capture as the BRRDF's reference if asked."""
    if not VS_DENSE[0]:
        return TAIL.format(sparse=sparse, reference="")
    angles = ", ".join("%.1f" % (5.0 * i) for i in range(31))
    return DENSE31.format(material=material, angles=angles) + TAIL.format(
        sparse=sparse, reference=', reference = "dense31_brrdf"'
    )


def uniform_angles(count):
    """count angles evenly over 0–150° on the 2.5° step, none at the dense 40°."""
    angles = []
    for i in range(count):
        a = round(150.0 * i / (count - 1) / 2.5) * 2.5
        if a == 40.0:
            a += 2.5
        angles.append(a)
    return angles


def bin_centre_angles(bins=32, top=150.0, dense=40.0):
    """One angle per θ_d bin (θ_d = α/2, 180°/bins of α each) up to `top`, at the 2.5° step nearest
    the bin's centre, leaving out the bin the dense angle holds."""
    width = 180.0 / bins
    angles = []
    for b in range(int(top / width) + 1):
        if int(dense / width) == b:
            continue
        angles.append(min(round((b + 0.5) * width / 2.5) * 2.5, top))
    return angles


def fixed(material, count, angles=None):
    text = HEADER.format(material=material).replace('name = "active"', 'name = "fixed_grid"')
    text += COMMON.format(material=material)
    angles = uniform_angles(count) if angles is None else angles
    listed = "\nangles_deg = [%s]" % ", ".join("%.1f" % a for a in angles)
    text += SPARSE.format(name="sparse", material=material, seed=3, angles_input="", angles_param=listed)
    return text + tail(material, "sparse_calibrated")


def run(binary, store, text, directory, name):
    path = os.path.join(directory, name + ".toml")
    with open(path, "w") as f:
        f.write(text)
    out = subprocess.run([binary, "run", path, "--store", store, "--json"], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit("%s failed:\n%s" % (name, out.stderr[-3000:]))
    metrics = {}
    for line in out.stdout.splitlines():
        record = json.loads(line)
        if "stage" in record:
            metrics[record["stage"]] = record.get("metrics", {})
    return metrics


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--materials", default="fluorescent_yellow,white_paper,speckled")
    parser.add_argument("--rounds", default="4,5,6,7")
    parser.add_argument("--store", default=os.path.join(ROOT, "target", "angle_curve_store"))
    parser.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "pipeline"))
    parser.add_argument("--write-pipeline", action="store_true")
    parser.add_argument("--plan", default="", help="choose_angles parameters, e.g. 'highlight_deg = 20.0; per_round = 2'")
    parser.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="give the plans the basis, so they model the bins' reconstruction noise (--no-noise: the interpolation alone)",
    )
    parser.add_argument(
        "--vs-dense",
        action="store_true",
        help="also capture the dense 31-angle reference (dense.toml) and compare each BRRDF with it",
    )
    parser.add_argument(
        "--select-pairs",
        type=int,
        default=5,
        help="pairs select_pairs ranks (with --plan 'pairs_per_angle = 5' the plans spend 5 per angle among them)",
    )
    parser.add_argument("--fixed", action=argparse.BooleanOptionalAction, default=True, help="also the fixed grids")
    parser.add_argument(
        "--bin-centres", action="store_true", help="also one angle per θ_d bin of 32, at its centre, in one session"
    )
    args = parser.parse_args()
    for setting in filter(None, (p.strip() for p in args.plan.split(";"))):
        key, value = (x.strip() for x in setting.split("=", 1))
        PLAN_SETTINGS[key] = value
    if not args.noise:
        PLAN_BASIS[0] = ""
    global COMMON
    COMMON = COMMON.replace("pairs = 5\n", "pairs = %d\n" % args.select_pairs)
    VS_DENSE[0] = args.vs_dense
    if args.write_pipeline:
        text = active("fluorescent_yellow", 7)
        name = "active.toml"
        if "pairs_per_angle" in PLAN_SETTINGS:
            # The pairs chosen per angle too: pipelines/active_pairs.toml.
            name = "active_pairs.toml"
            text = text.replace(HEADER_PAIRS[0], HEADER_PAIRS[1] % (args.select_pairs, PLAN_SETTINGS["pairs_per_angle"]))
            text = text.replace('name = "active"', 'name = "active_pairs"')
            text = text.replace(
                "5 pairs at angles chosen round by round",
                "%s of %d ranked pairs per angle on average, angles and their pairs chosen round by round"
                % (PLAN_SETTINGS["pairs_per_angle"], args.select_pairs),
            )
        with open(os.path.join(ROOT, "pipelines", name), "w") as f:
            f.write(text)
        return
    if not os.path.exists(args.binary):
        sys.exit("build the CLI first: cargo build --release")
    rounds = [int(r) for r in args.rounds.split(",")]
    print(
        "| material | angles | sparse angles | hours | speed-up vs 31 dense | BRRDF off highlight | BRRDF all bins "
        "| per pair off highlight, median / worst | reconstruction | off highlight vs the dense capture |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as directory:
        for material in args.materials.split(",") if args.bin_centres else []:
            m = run(args.binary, args.store, fixed(material, 0, bin_centre_angles()), directory, material + "_centres")
            print_row(material, "bin centres", m["sparse"]["angles"], m)
        for material in args.materials.split(","):
            for r in rounds:
                for strategy in ("chosen", "fixed grid") if args.fixed else ("chosen",):
                    name = "%s_%s_%d" % (material, strategy.replace(" ", "_"), r)
                    if strategy == "chosen":
                        m = run(args.binary, args.store, active(material, r), directory, name)
                        sparse = sum(m["plan%d" % i]["angles_chosen"] for i in range(1, r + 1))
                    else:
                        m = run(args.binary, args.store, fixed(material, 4 * r), directory, name)
                        sparse = m["sparse"]["angles"]
                    print_row(material, strategy, sparse, m)


def print_row(material, strategy, sparse, m):
    rec, brrdf = m["reconstructed"], m["brrdf"]
    print(
        "| %s | %s | %d | %.3f | %.2f× | %.3f %% | %.3f %% | %.2f / %.1f %% | %.3f %% | %s |"
        % (
            material,
            strategy,
            sparse,
            rec["acquisition_hours_steered"],
            rec["acquisition_speedup"],
            100 * brrdf["rel_rmse_nonhighlight"],
            100 * brrdf["rel_rmse"],
            100 * brrdf["rel_rmse_nonhighlight_pair_median"],
            100 * brrdf["rel_rmse_nonhighlight_pair_max"],
            100 * rec["rel_rmse"],
            "%.2f %%" % (100 * brrdf["rel_rmse_nonhighlight_vs_reference"])
            if "rel_rmse_nonhighlight_vs_reference" in brrdf
            else "",
        ),
        flush=True,
    )

if __name__ == "__main__":
    main()
