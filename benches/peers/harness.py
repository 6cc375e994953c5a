"""The peer harness: the project and the tool a user would otherwise pick, on the same inputs,
run alternately in one session; prints medians and ratios as a Markdown table.

Started by `benches/peers/run`, which makes the Python environment and builds the project side
(`cargo bench --bench peers`). The project never imports any of this at run time.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
EPS = np.finfo(np.float64).eps


def median(values):
    return statistics.median(values)


class Project:
    """The project's side: the peers bench binary (one timed run per call) and the CLI."""

    def __init__(self, bench, cli, work):
        self.bench, self.cli, self.work = bench, cli, work

    def task(self, name):
        out = subprocess.run([self.bench, name, str(self.work)], check=True, capture_output=True, text=True)
        return json.loads(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- HDR merge
def opencv_merge(work):
    """OpenCV's Robertson merge of the same frames, the three settings as its three channels.
    It takes 8-bit images only: the frames are dark-subtracted and scaled to 8 bits before its
    clock starts (work it is spared), each setting by its own brightest value (at 14 bits' full
    scale the dim UV setting would round to 0 in every frame), with a linear response."""
    import cv2

    light = np.load(work / "merge/light.npy").astype(np.float32)
    dark = np.load(work / "merge/dark.npy").astype(np.float32)
    times = np.load(work / "merge/times.npy").astype(np.float32)
    signal = light - dark
    brightest = signal.reshape(signal.shape[0], -1).max(axis=1)[:, None, None, None]
    frames8 = np.clip(np.rint(signal * (255.0 / brightest)), 0, 255).astype(np.uint8)
    series = [np.ascontiguousarray(np.moveaxis(frames8[:, k], 0, -1)) for k in range(frames8.shape[1])]
    response = np.repeat(np.arange(256, dtype=np.float32)[:, None, None], 3, axis=2)
    merge = cv2.createMergeRobertson()
    truth = np.load(work / "merge/truth.npy").astype(np.float64)

    def run():
        start = time.perf_counter()
        radiance = merge.process(series, times, response)
        seconds = time.perf_counter() - start
        # Robertson's radiance is relative: its scale is fitted to the truth, channel by channel.
        error2 = total2 = 0.0
        for s in range(3):
            estimate, t = radiance[..., s].astype(np.float64).ravel(), truth[s].ravel()
            lit = (t > 0) & np.isfinite(estimate)
            scale = np.dot(estimate[lit], t[lit]) / np.dot(estimate[lit], estimate[lit])
            error2 += np.sum((scale * estimate[lit] - t[lit]) ** 2)
            total2 += np.sum(t[lit] ** 2)
        return {"seconds": seconds, "samples": float(frames8.size), "rel_rmse": float(np.sqrt(error2 / total2))}

    return run


# ---------------------------------------------------------------- PCA
def scipy_pca(work):
    import scipy.linalg

    matrix = np.load(work / "pca/matrix.npy")

    def gesdd():
        start = time.perf_counter()
        sigma = scipy.linalg.svd(matrix, full_matrices=False, compute_uv=True, lapack_driver="gesdd")[1]
        return {"seconds": time.perf_counter() - start, "sigma": sigma}

    def gram_eigh():
        start = time.perf_counter()
        eigenvalues = np.linalg.eigh(matrix.T @ matrix)[0]
        sigma = np.sqrt(np.clip(eigenvalues[::-1], 0, None))
        return {"seconds": time.perf_counter() - start, "sigma": sigma}

    return gesdd, gram_eigh


def sigma_agreement(sigma, reference):
    """Largest relative difference over singular values above √ε·σ_max."""
    above = reference > np.sqrt(EPS) * reference[0]
    return float(np.max(np.abs(sigma[above] - reference[above]) / reference[above]))


# ---------------------------------------------------------------- Eq. 8
def numpy_eq8(work):
    """Eq. 8 in numpy as a user would write it: two float32 matrix products (BLAS sgemm), values
    and variances of all 170 pairs, pairs × pixels like the stage's output."""
    gain = np.load(work / "eq8/gain.npy").astype(np.float32)
    offset = np.load(work / "eq8/offset.npy").astype(np.float32)[:, None]
    measured = np.load(work / "eq8/measured.npy").astype(np.float32)
    variance = np.load(work / "eq8/variance.npy").astype(np.float32)
    values = np.empty((gain.shape[0], measured.shape[1]), np.float32)
    variances = np.empty_like(values)
    gain2 = gain * gain

    def run():
        start = time.perf_counter()
        np.matmul(gain, measured, out=values)
        np.add(values, offset, out=values)
        np.matmul(gain2, variance, out=variances)
        return {"seconds": time.perf_counter() - start, "pixels": measured.shape[1], "values": values}

    return run


# ---------------------------------------------------------------- render
RENDER = {"size": 256, "spp": 64, "distance": 3.6, "fov_deg": 36.0, "albedo": 0.5}


def sphere_mask():
    """Pixels whose centre ray meets the unit sphere well inside its outline (geometry only)."""
    n, fov = RENDER["size"], np.radians(RENDER["fov_deg"])
    half = np.tan(fov / 2)
    c = (np.arange(n) + 0.5) / n * 2 - 1
    x, y = np.meshgrid(c * half, c * half)
    angle = np.arctan(np.hypot(x, y))
    return angle < 0.95 * np.arcsin(1.0 / RENDER["distance"])


def noise_and_level(luminance_a, luminance_b):
    """Median relative standard error per pixel from two independent renders, and the sphere's
    luminance relative to the environment seen directly (exactly the albedo, 0.5)."""
    mask = sphere_mask()
    mean = 0.5 * (luminance_a + luminance_b)
    noise = np.median(np.abs(luminance_a - luminance_b)[mask] / np.sqrt(2) / mean[mask])
    corner = mean[:8, :8].mean()
    return float(noise), float(mean[mask].mean() / corner)


def mitsuba_render(variant):
    import mitsuba as mi

    mi.set_variant(variant)
    import drjit as dr

    size, spp = RENDER["size"], RENDER["spp"]

    def scene(seed):
        return mi.load_dict({
            "type": "scene",
            "integrator": {"type": "direct"},
            "sensor": {
                "type": "perspective", "fov": RENDER["fov_deg"], "fov_axis": "y",
                "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, RENDER["distance"]], target=[0, 0, 0], up=[0, 1, 0]),
                "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
            },
            "sphere": {"type": "sphere", "bsdf": {"type": "diffuse", "reflectance": {"type": "spectrum", "value": RENDER["albedo"]}}},
            "environment": {"type": "constant", "radiance": {"type": "spectrum", "value": 1.0}},
        })

    scenes = [scene(0), scene(1)]

    def run():
        mi.set_variant(variant)  # the runners alternate, and each variant has its own classes
        images = []
        start = time.perf_counter()
        for k, s in enumerate(scenes):
            image = mi.render(s, seed=k)
            dr.eval(image)
            dr.sync_thread()
            if k == 0:
                seconds = time.perf_counter() - start
            rgb = np.array(image)
            images.append(rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722)
        noise, level = noise_and_level(*images)
        return {"seconds": seconds, "samples": float(size * size * spp), "noise": noise, "level": level}

    return run


def project_render(project):
    def run():
        result = project.task("render")
        luminance = np.load(project.work / "render/project_luminance.npy").astype(np.float64)
        result["noise"], result["level"] = noise_and_level(luminance[0], luminance[1])
        return result

    return run


# ---------------------------------------------------------------- up-to-date check
def up_to_date(work, cli, stages=2000):
    """2,000 `file` stages against 2,000 make targets and a Snakemake workflow of 2,000 jobs,
    everything already done: each tool's whole process, as a user meets it."""
    root = work / "up_to_date"
    if not (root / "built").exists():
        shutil.rmtree(root, ignore_errors=True)
        (root / "inputs").mkdir(parents=True)
        toml = ['[pipeline]\nname = "files"\n']
        for i in range(stages):
            (root / "inputs" / f"{i}.txt").write_text(f"input {i}\n")
            toml.append(f'\n[stage.f{i}]\nkind = "file"\npath = "inputs/{i}.txt"\n')
        (root / "p.toml").write_text("".join(toml))
        targets = " ".join(f"out/{i}.txt" for i in range(stages))
        rules = "".join(f"out/{i}.txt: inputs/{i}.txt\n\tcp $< $@\n" for i in range(stages))
        (root / "out").mkdir()
        # No built-in rules: without this make searches them for every prerequisite (0.4 s here).
        (root / "Makefile").write_text(f"MAKEFLAGS += -r\nall: {targets}\n{rules}")
        (root / "Snakefile").write_text(
            f"rule all:\n    input: expand('smk/{{i}}.txt', i=range({stages}))\n"
            "rule copy:\n    input: 'inputs/{i}.txt'\n    output: 'smk/{i}.txt'\n    shell: 'cp {input} {output}'\n"
        )
        subprocess.run(["make", "-s", "-j2"], cwd=root, check=True)
        subprocess.run([snakemake(), "--cores", "2", "--quiet", "all"], cwd=root, check=True, capture_output=True)
        (root / "built").write_text("")
    # Every time, since the directory outlives builds of the project: a rebuilt kind's code
    # fingerprint reruns its stages here, untimed.
    subprocess.run([cli, "run", "p.toml", "--jobs", "2"], cwd=root, check=True, capture_output=True)
    time.sleep(2.1)  # past the store's 2 s timestamp granularity, as a user's inputs are
    # Once more: the store now trusts the stamps of what the first run wrote, and this no-op
    # run leaves the run stamp the timed runs are answered by.
    subprocess.run([cli, "run", "p.toml", "--jobs", "2"], cwd=root, check=True, capture_output=True)

    def timed(command, ok=(0,)):
        def run():
            start = time.perf_counter()
            code = subprocess.run(command, cwd=root, capture_output=True).returncode
            seconds = time.perf_counter() - start
            if code not in ok:
                raise RuntimeError(f"{' '.join(command)} exited {code} in {root}")
            return {"seconds": seconds}

        return run

    return (
        timed([cli, "run", "p.toml", "--jobs", "2"]),
        timed(["make", "-q"]),
        timed([snakemake(), "--cores", "2", "--quiet", "all"]),
    )


def snakemake():
    return str(Path(sys.executable).parent / "snakemake")


def main_job(cli):
    def run():
        with tempfile.TemporaryDirectory(prefix="peers-main-job-") as store:
            start = time.perf_counter()
            subprocess.run([cli, "run", "pipelines/capture.toml", "--store", store], cwd=ROOT, check=True, capture_output=True)
            return {"seconds": time.perf_counter() - start}

    return run


# ---------------------------------------------------------------- driver
def peers(work):
    """Every in-Python peer by name. Each runs in a process of its own, as the project's side
    does, so that no peer's idle thread pool (OpenBLAS and OpenCV spin for a while after a
    call) competes with the other side's run."""
    return {
        "opencv_merge": lambda: opencv_merge(work),
        "scipy_gesdd": lambda: scipy_pca(work)[0],
        "numpy_eigh": lambda: scipy_pca(work)[1],
        "numpy_eq8": lambda: numpy_eq8(work),
        "mitsuba_scalar_spectral": lambda: mitsuba_render("scalar_spectral"),
        "mitsuba_llvm_ad_spectral": lambda: mitsuba_render("llvm_ad_spectral"),
    }


def run_peer(name, work):
    """One peer in this process: three runs (the first warms its thread pool and JIT), the
    median time, arrays written beside the inputs."""
    runner = peers(work)[name]()
    results = [runner() for _ in range(3)]
    result = results[-1]
    result["seconds"] = median([r["seconds"] for r in results])
    if "sigma" in result:
        np.save(work / f"pca/{name}_sigma.npy", result.pop("sigma"))
    if "values" in result:
        np.save(work / "eq8/numpy_values.npy", result.pop("values"))
    print(json.dumps(result, default=float))


def peer_process(name, work):
    def run():
        out = subprocess.run([sys.executable, __file__, "--peer", name, "--work", str(work)],
                             check=True, capture_output=True, text=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    return run


def alternate(rounds, runners):
    """Runs every runner once per round, in turn, and keeps every result."""
    results = {name: [] for name in runners}
    for r in range(rounds):
        for name, runner in runners.items():
            results[name].append(runner())
        print(f"  round {r + 1}/{rounds} done", file=sys.stderr)
    return results


def seconds(results):
    return median([r["seconds"] for r in results])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True, help="directory for the shared inputs")
    parser.add_argument("--bench", help="the project's peers bench binary")
    parser.add_argument("--cli", help="the project's `pipeline` binary")
    parser.add_argument("--peer", help="run one peer in this process and print its JSON (the driver's own use)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--tasks", default="up_to_date,merge,pca,eq8,render,main_job")
    parser.add_argument("--json", type=Path, help="also write every measurement here")
    args = parser.parse_args()
    if args.peer:
        return run_peer(args.peer, args.work)
    if not (args.bench and args.cli):
        parser.error("--bench and --cli are needed (benches/peers/run passes them)")
    tasks = args.tasks.split(",")
    known = {"up_to_date", "merge", "pca", "eq8", "render", "main_job"}
    if unknown := [t for t in tasks if t not in known]:
        parser.error(f"unknown task(s) {', '.join(unknown)}: choose from {', '.join(sorted(known))}")
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")
    project = Project(args.bench, args.cli, args.work)
    if not (args.work / "merge/truth.npy").exists():
        subprocess.run([args.bench, "prepare", str(args.work)], check=True)
    rows, raw = [], {}

    def row(work, ours, peer, peer_value, our_value, unit, better_when_higher, note=""):
        ratio = our_value / peer_value if better_when_higher else peer_value / our_value
        rows.append(f"| {work} | {ours} | {peer} | {ratio:.2f}× | {note} |")

    if "up_to_date" in tasks:
        print("up-to-date check", file=sys.stderr)
        ours, make, smk = up_to_date(args.work, args.cli)
        r = raw["up_to_date"] = alternate(args.rounds, {"project": ours, "make": make, "snakemake": smk})
        p, m, s = seconds(r["project"]), seconds(r["make"]), seconds(r["snakemake"])
        row("up-to-date check, 2,000 `file` stages", f"{p * 1e3:.1f} ms", f"`make -q` {m * 1e3:.1f} ms", m, p, "s", False,
            "ratio < 1: slower than the peer")
        row("same, against Snakemake 9", f"{p * 1e3:.1f} ms", f"`snakemake` {s:.2f} s", s, p, "s", False)

    if "merge" in tasks:
        print("HDR merge", file=sys.stderr)
        r = raw["merge"] = alternate(args.rounds, {"project": lambda: project.task("merge"), "opencv": peer_process("opencv_merge", args.work)})
        p, o = r["project"], r["opencv"]
        ours_rate = p[0]["samples"] / seconds(p)
        peer_rate = o[0]["samples"] / seconds(o)
        row("HDR merge, 3 series × 7 exposures × 512²", f"{ours_rate / 1e6:.0f} M samples/s, rel. RMSE {p[0]['rel_rmse']:.4f}",
            f"OpenCV MergeRobertson {peer_rate / 1e6:.0f} M samples/s, rel. RMSE {o[0]['rel_rmse']:.4f} (8-bit input)",
            peer_rate, ours_rate, "", True, "per sample; the peer is spared dark subtraction")

    if "pca" in tasks:
        print("PCA", file=sys.stderr)
        r = raw["pca"] = alternate(args.rounds, {"project": lambda: project.task("pca"),
                                                 "gesdd": peer_process("scipy_gesdd", args.work),
                                                 "eigh": peer_process("numpy_eigh", args.work)})
        ours_sigma = np.load(args.work / "pca/project_sigma.npy")
        reference = np.load(args.work / "pca/scipy_gesdd_sigma.npy")
        p, g, e = seconds(r["project"]), seconds(r["gesdd"]), seconds(r["eigh"])
        agree = sigma_agreement(ours_sigma, reference)
        row("PCA 262,144 × 170 (Gram route)", f"{p:.3f} s, σ within {agree:.1e} of gesdd", f"scipy gesdd {g:.2f} s", g, p, "s", False)
        row("same, against numpy AᵀA + eigh", f"{p:.3f} s", f"numpy {e:.3f} s", e, p, "s", False,
            f"the stage's accuracy bound picks `{r['project'][0]['stage_route']}` here ({median([x['stage_route_seconds'] for x in r['project']]):.2f} s)")

    if "eq8" in tasks:
        print("Eq. 8", file=sys.stderr)
        ours_first = project.task("eq8")  # writes the inputs on first use
        r = raw["eq8"] = alternate(args.rounds, {"project": lambda: project.task("eq8"), "numpy": peer_process("numpy_eq8", args.work)})
        r["project"].insert(0, ours_first)
        pixels = ours_first["pixels"]
        p, n = seconds(r["project"]) / pixels * 1e9, seconds(r["numpy"]) / pixels * 1e9
        ours_values = np.load(args.work / "eq8/project_values.npy")
        peer_values = np.load(args.work / "eq8/numpy_values.npy")
        difference = float(np.max(np.abs(ours_values - peer_values)) / np.max(np.abs(ours_values)))
        row("Eq. 8, 262,144 pixels, m = 5 → 170 pairs (value + variance)", f"{p:.0f} ns/pixel (f64 sums)",
            f"numpy float32 sgemm {n:.0f} ns/pixel", n, p, "", False, f"outputs agree to {difference:.1e} of the largest")

    if "render" in tasks:
        print("render", file=sys.stderr)
        runners = {"project": project_render(project)}
        variants = ["scalar_spectral"] + (["llvm_ad_spectral"] if os.environ.get("DRJIT_LIBLLVM_PATH") else [])
        for v in variants:
            runners[v] = peer_process(f"mitsuba_{v}", args.work)
        r = raw["render"] = alternate(args.rounds, runners)

        def describe(results):
            rate = results[0]["samples"] / seconds(results)
            noise = median([x["noise"] for x in results])
            # Time to 1 % relative noise per pixel at this rate (noise falls as 1/√samples).
            to_one_percent = seconds(results) * (noise / 0.01) ** 2
            return rate, noise, to_one_percent, median([x["level"] for x in results])

        ours = describe(r["project"])
        for v in variants:
            peer = describe(r[v])
            row(f"render 256², 64 spp, diffuse sphere, constant environment (Mitsuba `{v}`)",
                f"{ours[0] / 1e6:.2f} M samples/s, noise {ours[1] * 100:.2f} %, to 1 %: {ours[2]:.2f} s, level {ours[3]:.3f}",
                f"{peer[0] / 1e6:.2f} M samples/s, noise {peer[1] * 100:.2f} %, to 1 %: {peer[2]:.2f} s, level {peer[3]:.3f}",
                peer[2], ours[2], "", False, f"ratio of time to equal noise; per sample {ours[0] / peer[0]:.2f}×")
        if "llvm_ad_spectral" not in variants:
            rows.append("| render, Mitsuba `llvm_ad_spectral` | | skipped: DRJIT_LIBLLVM_PATH not set (no libLLVM 19) | | |")

    if "main_job" in tasks:
        print("main job", file=sys.stderr)
        r = raw["main_job"] = alternate(max(1, min(args.rounds, 3)), {"project": main_job(args.cli)})
        rows.append(f"| main job cold, `pipeline run pipelines/capture.toml` (128²) | {seconds(r['project']):.1f} s | — | | target 10 s |")

    print("| work | this project | peer | ratio (≥ 1: project faster) | note |")
    print("|---|---|---|---:|---|")
    print("\n".join(rows))
    print(f"\nmedians of {args.rounds} alternated rounds; {os.cpu_count()} cores")
    if args.json:
        args.json.write_text(json.dumps(raw, indent=1, default=float))


if __name__ == "__main__":
    main()
