"""A sweep on disk: the manifest, the chunk files (checksummed, written atomically) and the
assembled results."""

from __future__ import annotations

import csv
import hashlib
import json
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxilc._files import atomic_savez, atomic_write
from jaxilc._study import RMSSummary, summarize

SWEEP_FORMAT = "jaxilc-sweep"
SWEEP_VERSION = 1
MANIFEST = "manifest.json"
CHUNKS = "chunks"
RESULTS = "results.npz"
SUMMARY = "summary.csv"


class SweepResult(NamedTuple):
    """A finished sweep. ``configs``: one dict per configuration, swept key → label (a number,
    or the name of a policy, plant or initial input); ``result``: dict field → array with
    leading axes ``(C, R)`` (configuration, realization), the fields of ``keep``;
    ``summary``: :class:`RMSSummary` of the rms, each ``(C, K+1)`` (``None`` when ``rms`` is
    not kept); ``folder``: where it lies."""

    configs: list
    result: dict
    summary: RMSSummary
    folder: Path


def write_json(path: Path, data) -> None:
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1)


def read_manifest(out: Path):
    path = out / MANIFEST
    if not path.exists():
        if any(out.iterdir()):
            raise ValueError(f"out {out} is not empty and holds no sweep ({MANIFEST} missing): choose another folder")
        return None
    try:
        manifest = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"out {out}: {MANIFEST} is unreadable: {err}") from err
    if manifest.get("format") != SWEEP_FORMAT or manifest.get("version") != SWEEP_VERSION:
        raise ValueError(f"out {out} holds a sweep of format {manifest.get('format')} version "
                         f"{manifest.get('version')}; this jaxilc writes {SWEEP_FORMAT} version {SWEEP_VERSION}")
    return manifest


def check_same_sweep(out, was, now):
    differ = [part for part in now["fingerprint"] if was["fingerprint"].get(part) != now["fingerprint"][part]]
    if differ:
        raise ValueError(f"out {out} holds another sweep: its {', '.join(differ)} differ from this one's; "
                         "choose another folder (nothing was overwritten)")
    if was["chunk_size"] != now["chunk_size"]:
        raise ValueError(f"out {out} holds this sweep in chunks of {was['chunk_size']}: pass chunk_size="
                         f"{was['chunk_size']} or None to continue it")


def _chunk_path(out: Path, index: int) -> Path:
    return out / CHUNKS / f"chunk-{index:06d}.npz"


def finished_chunks(out: Path, plan) -> set:
    done = set()
    for i, chunk in enumerate(plan.chunks):
        path = _chunk_path(out, i)
        if not path.exists():
            continue
        try:
            data = _read_chunk(path)
        except ValueError as err:
            warnings.warn(f"{err}: it is computed again", stacklevel=3)
            continue
        if data["configs"].tolist() == chunk["configs"] and data["realizations"].tolist() == chunk["realizations"]:
            done.add(i)
    return done


def write_chunk(out: Path, index: int, plan, result) -> None:
    chunk = plan.chunks[index]
    arrays = {f"field_{f}": a for f, a in result["fields"].items()}
    arrays["configs"] = np.asarray(chunk["configs"])
    arrays["realizations"] = np.asarray(chunk["realizations"])
    arrays["env"] = np.frombuffer(json.dumps(result["env"]).encode(), np.uint8)
    body = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())).hexdigest()
    arrays["checksum"] = np.frombuffer(body.encode(), np.uint8)
    atomic_savez(_chunk_path(out, index), arrays)


def _read_chunk(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        checksum = arrays.pop("checksum").tobytes().decode()
    except Exception as err:
        raise ValueError(f"{path} is truncated or corrupted") from err
    if hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())).hexdigest() != checksum:
        raise ValueError(f"{path} is corrupted (checksum)")
    arrays["env"] = json.loads(arrays["env"].tobytes())
    return arrays


def assemble(out: Path) -> SweepResult:
    manifest = read_manifest(out)
    n_configs, R = len(manifest["configs"]), manifest["realizations"]
    result, envs, missing = {}, [], []
    for i in range(manifest["chunks"]):
        path = _chunk_path(out, i)
        if not path.exists():
            missing.append(i)
            continue
        data = _read_chunk(path)
        envs.append(json.dumps(data["env"], sort_keys=True))
        for f in manifest["keep"]:
            a = data[f"field_{f}"]
            if f not in result:
                result[f] = np.zeros((n_configs, R, *a.shape[1:]), a.dtype)
            result[f][data["configs"], data["realizations"]] = a
    if missing:
        raise ValueError(f"{out}: {len(missing)} of {manifest['chunks']} chunks are not done yet "
                         f"(first: {missing[0]}); run the same sweep again to finish it")
    if len(set(envs)) > 1:
        warnings.warn(f"{out}: chunks were computed in {len(set(envs))} different environments (jaxlib, CPU or "
                      "core count): their bits may differ from a run on one machine", stacklevel=3)
    summary = summarize(result["rms"]) if "rms" in result else None
    if not (out / RESULTS).exists():
        atomic_savez(out / RESULTS, result)
        if summary is not None:
            _write_summary(out / SUMMARY, manifest, result, summary)
    return SweepResult(manifest["configs"], result, summary, out)


def _write_summary(path: Path, manifest, result, summary: RMSSummary) -> None:
    failed = None
    if "status" in result:
        from jaxilc._status import Status

        failed = Status.rejected(result["status"]).any(axis=2).sum(axis=1)
    with atomic_write(path, "w") as f:
        writer = csv.writer(f)
        head = ["config", *manifest["keys"], "realizations", "rms_initial_mean", "rms_final_mean", "rms_final_std",
                "rms_final_median", "rms_final_q05", "rms_final_q95"]
        writer.writerow([*head, *(["realizations_with_failed_steps"] if failed is not None else [])])
        for c, labels in enumerate(manifest["configs"]):
            row = [c, *(labels.get(k, "") for k in manifest["keys"]), manifest["realizations"],
                   repr(float(summary.mean[c, 0])),
                   *(repr(float(s[c, -1])) for s in (summary.mean, summary.std, summary.median, summary.q05,
                                                       summary.q95))]
            writer.writerow([*row, *([int(failed[c])] if failed is not None else [])])


def load_sweep(out) -> SweepResult:
    """The :class:`SweepResult` of the finished sweep in folder ``out``; ``ValueError`` if
    chunks are missing (a rerun of the same :func:`sweep` finishes it)."""
    out = Path(out)
    if not (out / MANIFEST).is_file():
        raise ValueError(f"{out} holds no sweep ({MANIFEST} missing)")
    return assemble(out)


