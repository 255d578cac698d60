"""High-dimensional constrained IK of a humanoid: projections vs plain constraints (Section 3.5.1).

The thesis used the 32-DoF TALOS; offline we use the 21-DoF MuJoCo humanoid that pybullet_data
ships (``mjcf/humanoid.xml``: abdomen 3, hips 3+3, knees 2, ankles 2+2, shoulders 2+2, elbows 2;
torso fixed in the world). pytorch-kinematics does not load bodies with several joints, so each such
body is split into a chain of coincident single-joint bodies (kinematically identical; checked
against MuJoCo's own forward kinematics in the tests). Link masses and centres of mass come from
MuJoCo's compiled model (``inertiafromgeom``). Problem (3.14):

    min_{q ∈ C_q} ‖q − q₀‖²  s.t.  feet poses = reference (equality, position + rotation),
                                    CoM ∈ box,  right hand ∈ sphere,

with C_q the joint limits. Two ALSPG formulations are compared from the same random initial
configurations q₀ (uniform within the limits):

1. ``proj``: feet as a zero set, CoM in a :class:`~anticipatory.control.projections.BoxInside`, hand in a
   :class:`~anticipatory.control.projections.QuadricShell` ball — three projection constraints;
2. ``h``: all constraints in h(q) = 0: the feet errors, Σ max(0, |CoM − c| − w) (Theorem 1) and
   max(0, ‖p_hand − c‖ − r), one equality constraint.

Reported: n_f and n_j (mean ± std over initial configurations), success rate, time. Thesis (TALOS):
n_f = 897.64 ± 82.84, n_j = 883.44 ± 81.7 (projections) vs 6459.4 ± 3756.8 / 3791.79 ± 1061.05,
from 1000 random initial configurations.

The starts are solved as one batch per chunk (ALSPG is batched; each start keeps its own counters,
so n_f depends on the chunking only through round-off — the batched kinematics round differently —
but a chunk runs until its slowest start stops). The kinematics are the chain's, compiled
(:mod:`anticipatory.control.robots.compiled_kinematics`, exact reverse mode; ≈ 3× cheaper per evaluation than
pytorch-kinematics' own batched path, whose analytical gradient is ~1e-6 off on this model's
float32 axes). With ``--chunk N --resume DIR`` every chunk of N starts writes
``DIR/chunk_XXXX.json`` (per-start n_f, n_j, convergence, success; keyed by the starts, the
options and the kinematics path) and a rerun skips the chunks already there; several workers can
share ``DIR`` (a chunk being solved is locked through ``DIR/chunk_XXXX.claim``); the summary is over
the chunks finished in order (``inits_done``), so a long 1000-start run can be stopped, resumed and
spread over the cores (run the command once per core):

    python -m anticipatory.experiments.ik.humanoid --inits 1000 --chunk 25 --resume docs/results/ik_humanoid_chunks \
        --out docs/results
"""

from __future__ import annotations

import json
import time
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from anticipatory.control.projections import Bounds, BoxInside, QuadricShell, ZeroSet
from anticipatory.control.robots.compiled_kinematics import TreeKinematics, forward_kinematics
from anticipatory.control.spg import Constraint, alspg
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["Humanoid", "split_composite_joints", "solve", "solve_chunks", "main"]

NAME = "ik_humanoid"
D = torch.float64
THESIS = {"proj": {"n_f": (897.64, 82.84), "n_j": (883.44, 81.7)},
          "h": {"n_f": (6459.4, 3756.8), "n_j": (3791.79, 1061.05)}}  # fmt: skip


def humanoid_xml_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "mjcf" / "humanoid.xml"


def split_composite_joints(xml: str) -> tuple[str, dict[str, str]]:
    """Rewrite an MJCF so that every body has at most one joint, located at its body's origin.

    A body B (pos, quat) with hinge joints j₁ … j_k at positions p₁ … p_k (body frame) becomes
    B (pos, quat, no joint) → B__j₁ (pos p₁, joint j₁ at 0) → B__j₁__back (pos −p₁) → … and the geoms,
    sites and child bodies move to the last body: the rotation about an axis through pᵢ is
    Trans(pᵢ) R Trans(−pᵢ), exactly as MuJoCo composes a body's joints. pytorch-kinematics neither
    loads bodies with several joints nor applies a joint's position that way, so zero joint
    positions make both agree. Intermediate bodies get a negligible inertia (1e−9 kg), which MuJoCo
    requires of moving bodies.

    Returns:
        the new XML and the map original body name → body that now carries its geoms.
    """
    root = ET.fromstring(xml)
    mapping: dict[str, str] = {}
    for body in list(root.iter("body")):
        name = body.get("name")
        joints = [c for c in body if c.tag == "joint"]
        if not joints or (len(joints) == 1 and _vec(joints[0].get("pos")) == [0.0, 0.0, 0.0]):
            mapping[name] = name
            continue
        others = [c for c in body if c.tag != "joint"]
        for c in joints + others:
            body.remove(c)
        parent = body
        for j in joints:
            p = _vec(j.get("pos"))
            hinge = ET.SubElement(parent, "body", {"name": f"{name}__{j.get('name')}", "pos": _fmt(p)})
            _tiny_inertia(parent)
            j.set("pos", "0 0 0")
            hinge.append(j)
            parent = hinge
            if p != [0.0, 0.0, 0.0]:
                back = ET.SubElement(parent, "body", {"name": f"{name}__{j.get('name')}__back",
                                                      "pos": _fmt([-v for v in p])})  # fmt: skip
                _tiny_inertia(parent)
                parent = back
        for c in others:
            parent.append(c)
        mapping[name] = parent.get("name")
    return ET.tostring(root, encoding="unicode"), mapping


def _vec(s: str | None) -> list[float]:
    return [0.0, 0.0, 0.0] if s is None else [float(v) for v in s.split()]


def _fmt(v: list[float]) -> str:
    return " ".join(repr(float(x)) for x in v)


def _tiny_inertia(body: ET.Element) -> None:
    if body.find("inertial") is None and body.find("geom") is None:
        body.append(ET.Element("inertial", {"pos": "0 0 0", "mass": "1e-9", "diaginertia": "1e-12 1e-12 1e-12"}))


class _IntKeyMap(dict):
    def __getitem__(self, key):
        return super().__getitem__(int(key))


class Humanoid:
    """Differentiable kinematics of the split humanoid: frames, CoM, feet and hand (torch, batched)."""

    def __init__(self) -> None:
        import mujoco
        import pytorch_kinematics as pk
        import pytorch_kinematics.mjcf as pk_mjcf

        # pytorch-kinematics keys its joint-type map by the mjtJoint enum, which this MuJoCo version
        # does not compare equal to the int32 it reads back: look the type up by its integer value.
        pk_mjcf.JOINT_TYPE_MAP = _IntKeyMap({int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()})
        xml, self.body_map = split_composite_joints(humanoid_xml_path().read_text())
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.chain = pk.build_chain_from_mjcf(xml).to(dtype=D)
        self.joint_names = self.chain.get_joint_parameter_names()
        m = self.model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)]
        self.bodies = [(n, float(m.body_mass[i]), torch.tensor(m.body_ipos[i], dtype=D))
                       for i, n in enumerate(names) if m.body_mass[i] > 0]  # fmt: skip
        self.mass = sum(b[1] for b in self.bodies)
        # joint limits (radians) in the chain's joint order
        jid = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i): i for i in range(m.njnt)}
        rng = np.stack([m.jnt_range[jid[n]] for n in self.joint_names])
        self.lower = torch.tensor(rng[:, 0], dtype=D)
        self.upper = torch.tensor(rng[:, 1], dtype=D)
        self.qpos_index = [int(m.jnt_qposadr[jid[n]]) for n in self.joint_names]
        self.foot_bodies = [self.body_map["right_foot"], self.body_map["left_foot"]]
        self.hand_body = self.body_map["right_lower_arm"]
        self.hand_offset = torch.tensor([0.18, 0.18, 0.18], dtype=D)  # the right_hand geom

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    def frames(self, q: torch.Tensor) -> dict:
        """Body transforms, each a ``(*B, 4, 4)`` tensor, for ``q (*B, dof)``."""
        lead = q.shape[:-1]
        tf = self.chain.forward_kinematics(q.reshape(-1, self.dof))
        return {k: v.get_matrix().reshape(*lead, 4, 4) for k, v in tf.items()}

    def features(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """CoM ``(*B, 3)``, right-hand position ``(*B, 3)``, feet poses ``(*B, 24)`` (positions and
        flattened rotations of both feet).

        From the chain's stacked transforms (:func:`anticipatory.control.robots.compiled_kinematics.forward_kinematics`:
        the chain's ``forward_kinematics_tensor`` compiled, with an exact backward) rather than
        :meth:`frames`' dict of per-frame ``Transform3d`` objects: the same values, ~7× cheaper with
        a gradient than the chain's own stacked path (the IK's hot path)."""
        if not hasattr(self, "_feature_map"):
            idx = {n: i for i, n in self.chain.idx_to_frame.items()}
            self._frame_index = idx
            self._mass_frames = torch.tensor([idx[n] for n, _, _ in self.bodies])
            self._masses = torch.tensor([m for _, m, _ in self.bodies], dtype=D)
            self._ipos = torch.stack([p for _, _, p in self.bodies])  # (nb, 3)
            self._tree = TreeKinematics.from_chain(self.chain)
            # the features are linear in the transforms' entries: one (F·16, 30) map, read off the
            # formula of :meth:`features_of_transforms` by its (constant) Jacobian
            F = len(idx)
            jac = torch.func.jacrev(lambda T: torch.cat(self.features_of_transforms(T[:, None]), -1)[0])
            self._feature_map = jac(torch.zeros(F, 4, 4, dtype=D)).reshape(30, F * 16).T.contiguous()
        lead = q.shape[:-1]
        T = forward_kinematics(self.chain, q.reshape(-1, self.dof), self._tree)  # (F, N, 4, 4)
        f = T.permute(1, 0, 2, 3).reshape(T.shape[1], -1) @ self._feature_map  # (N, 30)
        return f[:, :3].reshape(*lead, 3), f[:, 3:6].reshape(*lead, 3), f[:, 6:].reshape(*lead, 24)

    def features_of_transforms(self, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`features` from the stacked transforms ``T (F, N, 4, 4)``: CoM = mass-weighted mean of
        the bodies' CoMs ``R_b c_b + t_b``, hand = ``R_h o + t_h``, feet = positions and rotations."""
        idx = self._frame_index
        Tb = T[self._mass_frames]  # (nb, N, 4, 4)
        pts = (Tb[..., :3, :3] @ self._ipos[:, None, :, None]).squeeze(-1) + Tb[..., :3, 3]
        com = (self._masses[:, None, None] * pts).sum(0) / self.mass
        Th = T[idx[self.hand_body]]
        hand = Th[..., :3, :3] @ self.hand_offset + Th[..., :3, 3]
        feet = torch.cat([torch.cat([T[idx[b]][..., :3, 3], T[idx[b]][..., :3, :3].flatten(-2)], -1)
                          for b in self.foot_bodies], -1)  # fmt: skip
        return com, hand, feet


def solve(hum: Humanoid, q0: torch.Tensor, mode: str, task: dict, **opts) -> dict:
    """Solve (3.14) for a batch ``q0 (B, dof)`` with ``mode`` ``"proj"`` or ``"h"``."""
    feet_ref, com_c, com_w, hand_c, hand_r = (task[k] for k in ("feet", "com_c", "com_w", "hand_c", "hand_r"))
    cache: dict = {}

    def feats(q: torch.Tensor):
        if cache.get("q") is not q:
            cache["q"], cache["v"] = q, hum.features(q)
        return cache["v"]

    def cost(q: torch.Tensor) -> torch.Tensor:
        return ((q - q0) ** 2).sum(-1)

    if mode == "proj":
        cons = [
            Constraint(lambda q: feats(q)[2] - feet_ref, ZeroSet(), "feet"),
            Constraint(lambda q: feats(q)[0], BoxInside(com_w, com_c), "com"),
            Constraint(lambda q: feats(q)[1], QuadricShell.ball(hand_r, hand_c), "hand"),
        ]
    elif mode == "h":

        def h(q: torch.Tensor) -> torch.Tensor:
            com, hand, feet = feats(q)
            box = torch.relu((com - com_c).abs() - com_w).sum(-1, keepdim=True)  # Theorem 1
            ball = torch.relu((hand - hand_c).norm(dim=-1, keepdim=True) - hand_r)
            return torch.cat([feet - feet_ref, box, ball], -1)

        cons = [Constraint(h, ZeroSet(), "h")]
    else:
        raise ValueError(f"mode must be one of ['proj', 'h'], got {mode!r}")
    t0 = time.perf_counter()
    res = alspg(cost, q0.clone(), cons, Bounds(hum.lower, hum.upper), **opts)
    dt = time.perf_counter() - t0
    com, hand, feet = hum.features(res.x)
    ok = (
        ((com - com_c).abs() <= com_w + 1e-3).all(-1)
        & ((hand - hand_c).norm(dim=-1) <= hand_r + 1e-3)
        & ((feet - feet_ref).abs().amax(-1) <= 1e-3)
    )
    return {"res": res, "time_s": dt, "success": ok}


def make_task(hum: Humanoid) -> dict:
    """Feet at their pose for the reference configuration, a CoM box 2 cm ahead of its CoM, and a
    hand sphere (radius 5 cm) 15 cm ahead of and above its hand."""
    q_ref = (0.5 * (hum.lower + hum.upper)).clamp(-0.3, 0.3)
    q_ref = torch.maximum(torch.minimum(q_ref, hum.upper), hum.lower)
    com, hand, feet = hum.features(q_ref[None])
    return {
        "q_ref": q_ref, "feet": feet[0], "com_c": com[0] + torch.tensor([0.02, 0.0, 0.0], dtype=D),
        "com_w": torch.tensor([0.02, 0.02, 0.05], dtype=D),
        "hand_c": hand[0] + torch.tensor([0.15, 0.0, 0.15], dtype=D), "hand_r": 0.05,
    }  # fmt: skip


def _stats(x: torch.Tensor) -> dict:
    a = x.to(D)
    return {"mean": float(a.mean()), "std": float(a.std()) if a.numel() > 1 else 0.0}


OPTS = dict(eps=1e-4, eps_con=1e-4, eps_delta=1e-6, max_outer=30, max_inner=500)


def _per_start(r: dict) -> dict:
    res = r["res"]
    return {"n_f": res.n_f.tolist(), "n_j": res.n_j.tolist(), "converged": res.converged.tolist(),
            "success": r["success"].tolist(), "outer_iterations": res.iterations.tolist(),
            "time_s": r["time_s"]}  # fmt: skip


KINEMATICS = "compiled-fk/exact-vjp"  # written into every chunk's key: chunks of another path do not mix


def _claim(path: Path):
    """Claim a chunk for this process: an exclusive, non-blocking advisory lock on ``path`` (its
    ``.claim`` file; ``filelock``, ``flock`` on POSIX), held while the chunk is solved, so two workers
    on one resume folder never solve the same chunk. The OS drops the lock of a worker that dies, so
    its claim is simply taken over. Returns the held lock, or ``None`` when another worker holds it."""
    from filelock import FileLock, Timeout

    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        return None
    return lock


def solve_chunks(
    hum: Humanoid, q0: torch.Tensor, task: dict, opts: dict, chunk: int, resume: Path | None = None,
    max_chunks: int | None = None,
) -> tuple[dict, int]:
    """Both formulations on ``q0 (n, dof)`` in chunks of ``chunk`` starts (one batch each).

    With ``resume`` a folder, each chunk is read from / written to ``resume/chunk_XXXX.json`` (a
    chunk written for another ``q0``, ``opts`` or kinematics path raises ``ValueError``); a chunk
    being solved is locked through ``resume/chunk_XXXX.claim`` (:func:`_claim`) so that several
    workers can share one folder (each skips the chunks another one holds; a dead worker's lock is
    released by the OS). ``max_chunks`` limits the chunks solved in this call. Returns the
    per-start lists ``{mode: {n_f, n_j, converged, success, outer_iterations}}`` over the finished
    chunks (in order, up to the first missing one) and the number of starts in them.
    """
    from tqdm import tqdm

    from anticipatory.experiments.common import atomic_write_json

    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    n = q0.shape[0]
    n_chunks = -(-n // chunk)
    if resume is not None:
        resume.mkdir(parents=True, exist_ok=True)

    def key_of(q: torch.Tensor) -> dict:
        return {"q0_sum": float(q.sum()), "size": int(q.shape[0]), "kinematics": KINEMATICS,
                "opts": {k: float(v) for k, v in opts.items()}}  # fmt: skip

    def check(data: dict, key: dict, path: Path) -> dict:
        k = data["key"]
        if (k["size"] != key["size"] or abs(k["q0_sum"] - key["q0_sum"]) > 1e-9 * (1 + abs(key["q0_sum"]))
                or k["opts"] != key["opts"] or k.get("kinematics") != key["kinematics"]):  # fmt: skip
            raise ValueError(f"{path} was written for other starts, options or kinematics; use another resume folder")
        return data

    results: dict[int, dict] = {}
    solved = 0
    for c in tqdm(range(n_chunks), desc="IK chunks"):
        q = q0[c * chunk:(c + 1) * chunk]
        key = key_of(q)
        if resume is None:
            if max_chunks is not None and solved >= max_chunks:
                break
            results[c] = {"key": key, **{m: _per_start(solve(hum, q, m, task, **opts)) for m in ("proj", "h")}}
            solved += 1
            continue
        path = resume / f"chunk_{c:04d}.json"
        if path.exists():
            results[c] = check(json.loads(path.read_text()), key, path)
            continue
        if max_chunks is not None and solved >= max_chunks:
            break
        claim = path.with_suffix(".claim")
        lock = _claim(claim)
        if lock is None:
            continue  # another worker holds it
        try:
            if path.exists():  # finished between our check and our claim
                results[c] = check(json.loads(path.read_text()), key, path)
                continue
            data = {"key": key, **{m: _per_start(solve(hum, q, m, task, **opts)) for m in ("proj", "h")}}
            atomic_write_json(path, data)
            results[c] = data
            solved += 1
        finally:
            lock.release()
            claim.unlink(missing_ok=True)
    out = {m: {k: [] for k in ("n_f", "n_j", "converged", "success", "outer_iterations")} for m in ("proj", "h")}
    times = {"proj": 0.0, "h": 0.0}
    done = 0
    for c in range(n_chunks):  # the summary: finished chunks in order, up to the first missing one
        path = None if resume is None else resume / f"chunk_{c:04d}.json"
        if c not in results and path is not None and path.exists():  # written meanwhile by another worker
            results[c] = check(json.loads(path.read_text()), key_of(q0[c * chunk:(c + 1) * chunk]), path)
        if c not in results:
            break
        data = results[c]
        for m in ("proj", "h"):
            for k in out[m]:
                out[m][k].extend(data[m][k])
            times[m] += data[m]["time_s"]
        done += data["key"]["size"]
    for m in ("proj", "h"):
        out[m]["time_s"] = times[m]
    return out, done


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--inits", type=int, default=1000, help="random initial configurations")
    parser.add_argument("--chunk", type=int, default=None, help="starts per batch (default: all in one)")
    parser.add_argument("--resume", type=Path, default=None, help="folder of per-chunk results (resumable)")
    parser.add_argument("--max-chunks", type=int, default=None, help="solve at most this many new chunks")
    args = parser.parse_args(argv)
    n = 2 if args.quick else args.inits
    hum = Humanoid()
    task = make_task(hum)
    gen = torch.Generator().manual_seed(args.seed)
    q0 = hum.lower + (hum.upper - hum.lower) * torch.rand(n, hum.dof, generator=gen, dtype=D)
    opts = dict(OPTS, max_inner=100, max_outer=4) if args.quick else OPTS
    per, done = solve_chunks(hum, q0, task, opts, args.chunk or n, args.resume, args.max_chunks)
    if done == 0:
        raise SystemExit("no chunk finished")
    out = {}
    for mode in ("proj", "h"):
        p = per[mode]
        out[mode] = {
            "n_f": _stats(torch.tensor(p["n_f"])), "n_j": _stats(torch.tensor(p["n_j"])),
            "success_rate": float(np.mean(p["success"])), "converged_rate": float(np.mean(p["converged"])),
            "time_s": p["time_s"], "outer_iterations": _stats(torch.tensor(p["outer_iterations"])),
        }  # fmt: skip
    both = np.asarray(per["proj"]["success"]) & np.asarray(per["h"]["success"])
    metrics = {
        "quick": args.quick, "robot": "pybullet_data mjcf/humanoid.xml (MuJoCo humanoid)", "dof": hum.dof,
        "inits": n, "inits_done": done, "chunk": args.chunk or n, "seed": args.seed, "options": opts,
        "summary": out,
        "ratio_h_over_proj": {k: out["h"][k]["mean"] / out["proj"][k]["mean"] for k in ("n_f", "n_j")},
        "ratio_h_over_proj_both_successful": {
            k: float(np.mean(np.asarray(per["h"][k])[both]) / np.mean(np.asarray(per["proj"][k])[both]))
            if both.any() else float("nan") for k in ("n_f", "n_j")
        },
        "both_successful": int(both.sum()),
        "per_start": {m: {k: v for k, v in per[m].items() if k != "time_s"} for m in per},
        "thesis": THESIS,
    }  # fmt: skip

    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key in zip(axes, ("n_f", "n_j")):
        for i, (m, lab) in enumerate((("proj", "projections"), ("h", "all in h(·)"))):
            ax.bar([i], [out[m][key]["mean"]], yerr=[out[m][key]["std"]], color=f"C{i}", capsize=4,
                   label=f"{lab}: mean ± std over {done} starts")  # fmt: skip
        ax.errorbar([0.25, 1.25], [THESIS[m][key][0] for m in ("proj", "h")],
                    yerr=[THESIS[m][key][1] for m in ("proj", "h")], fmt="kx", capsize=3,
                    label="thesis (32-DoF TALOS, 1000 starts)")  # fmt: skip
        ax.set_xticks([0, 1], ["projections", "all in h(·)"])
        ax.set_title(f"{key}, {hum.dof}-DoF humanoid, {done} of {n} starts", fontsize=10)
        ax.set_ylabel(("objective evaluations" if key == "n_f" else "gradient evaluations") + " (count)")
        ax.legend(fontsize=7)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
