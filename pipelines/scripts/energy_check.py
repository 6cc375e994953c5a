"""Energy conservation of a binned bispectral BRRDF, checked independently of the project's code.

For every excitation band i and incident angle theta_i, the directional albedo
    a_i(theta_i) = sum over emission bands o of  integral over the hemisphere of R[o][i](w_i, w_o) cos(theta_o) dw_o
is the fraction of the light arriving in band i that leaves the surface in any band. A physical
material has a_i <= 1. The Rusinkiewicz coordinates are computed here from their definition
(README "Resampling": sqrt(theta_h / (pi/2)), theta_d / (pi/2), phi_d / pi, phi_d folded into
[0, pi)); bins are looked up at the nearest bin centre, on a midpoint grid of outgoing directions.

Outputs: report/energy.json (the albedo table), and `conserving`: the same BRRDF with each
excitation column scaled by min(1, 1 / max albedo), so that it conserves energy at every angle.
"""
import json
import os
import pathlib

import numpy as np

params = json.load(open(os.environ["PIPELINE_PARAMS"]))
source = pathlib.Path(os.environ["PIPELINE_INPUT_BRRDF"])
info = json.load(open(source / "resample.json"))
if info["parameterization"] != "rusinkiewicz":
    raise SystemExit(f"this check reads Rusinkiewicz bins, not {info['parameterization']!r}")
tensor = np.load(source / "brrdf.npy", mmap_mode="r")
bins = info["bins"]
pairs = info["pairs"]

n_theta, n_phi = params.get("directions", [90, 180])
theta_o = (np.arange(n_theta) + 0.5) * (np.pi / 2) / n_theta
phi_o = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
theta_o, phi_o = np.meshgrid(theta_o, phi_o, indexing="ij")
wo = np.stack([np.sin(theta_o) * np.cos(phi_o), np.sin(theta_o) * np.sin(phi_o), np.cos(theta_o)], axis=-1).reshape(-1, 3)
solid_angle = (np.sin(theta_o) * (np.pi / 2 / n_theta) * (2 * np.pi / n_phi)).reshape(-1)
weight = solid_angle * wo[:, 2]


def rusinkiewicz_bins(wi, wo):
    h = wi + wo
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    theta_h = np.arccos(np.clip(h[:, 2], -1, 1))
    phi_h = np.arctan2(h[:, 1], h[:, 0])
    # d = R_y(-theta_h) R_z(-phi_h) wi
    c, s = np.cos(-phi_h), np.sin(-phi_h)
    x, y, z = c * wi[:, 0] - s * wi[:, 1], s * wi[:, 0] + c * wi[:, 1], wi[:, 2]
    c, s = np.cos(-theta_h), np.sin(-theta_h)
    d = np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)
    theta_d = np.arccos(np.clip(d[:, 2], -1, 1))
    phi_d = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)
    coords = np.stack([np.sqrt(theta_h / (np.pi / 2)), theta_d / (np.pi / 2), phi_d / np.pi], axis=-1)
    index = np.clip((coords * bins).astype(int), 0, bins - 1)
    return (index[:, 0] * bins + index[:, 1]) * bins + index[:, 2]


excitations = sorted({p["excitation"]["band"] for p in pairs if "band" in p["excitation"]})
flat = np.asarray(tensor).reshape(len(pairs), -1)
table = []
for theta_i_deg in params.get("theta_i_deg", [0, 15, 30, 45, 60, 75]):
    t = np.radians(theta_i_deg)
    wi = np.broadcast_to(np.array([np.sin(t), 0.0, np.cos(t)]), wo.shape)
    cells = rusinkiewicz_bins(wi, wo)
    per_pair = flat[:, cells].astype(np.float64) @ weight
    for band in excitations:
        rows = [k for k, p in enumerate(pairs) if p["excitation"].get("band") == band]
        reflected = sum(per_pair[k] for k in rows if pairs[k]["emission"] == band)
        total = float(sum(per_pair[k] for k in rows))
        table.append({"theta_i_deg": theta_i_deg, "excitation_nm": band, "albedo": total,
                      "reflected": float(reflected), "reradiated": total - float(reflected)})

worst = max(table, key=lambda r: r["albedo"])
limit = params.get("limit", 1.0)
scale = {}
for band in excitations:
    peak = max(r["albedo"] for r in table if r["excitation_nm"] == band)
    scale[band] = min(1.0, limit / peak) if peak > 0 else 1.0

report = pathlib.Path(os.environ["PIPELINE_OUTPUT_REPORT"])
json.dump({"definition": __doc__.strip().splitlines()[0], "limit": limit, "albedo": table,
           "scale_per_excitation_nm": scale}, open(report / "energy.json", "w"), indent=1)

conserving = pathlib.Path(os.environ["PIPELINE_OUTPUT_CONSERVING"])
factors = np.array([scale.get(p["excitation"].get("band"), 1.0) for p in pairs], dtype=np.float32)
np.save(conserving / "brrdf.npy", np.asarray(tensor) * factors[:, None, None, None])
os.link(source / "mask.npy", conserving / "mask.npy")  # unchanged: a link, not a copy
json.dump(dict(info, energy_scale=scale), open(conserving / "resample.json", "w"), indent=1)

metrics = {
    "albedo_max": worst["albedo"],
    "albedo_max_theta_i_deg": worst["theta_i_deg"],
    "albedo_max_excitation_nm": worst["excitation_nm"],
    "cases_over_limit": sum(r["albedo"] > limit for r in table),
    "scaled_excitation_bands": sum(s < 1.0 for s in scale.values()),
}
json.dump(metrics, open(os.environ["PIPELINE_METRICS"], "w"))
print(f"albedo max {worst['albedo']:.4f} at {worst['excitation_nm']:.0f} nm, theta_i {worst['theta_i_deg']} deg; "
      f"{metrics['cases_over_limit']} of {len(table)} (band, angle) cases over {limit}")
