"""Over- and under-confident policies: every policy's temperatures per task (shared and per head)
with its NLL and translation ECE before / after calibration and their episode-bootstrap
intervals, in one table and one figure (T against training length).

Each policy is calibrated on the calib demos (``uatorchrl calibrate``, shared T, no reliability
plots) into ``outputs/ten_task/regimes/<name>/shared`` (tracked), the ten-task snapshots also with
``per_head=true`` (``.../per_head``); of the fine-tuning snapshots only the chosen one
(``--chosen``) has per-head temperatures, from its shipped calibration. A folder that already
holds its ``calibration.json`` is read, not refitted (an interrupted run resumes); a policy of
the earlier ``regimes.json`` that no scan lists but whose calibration is there is read again from
it (a fine-tuning run's folder in ``runs/`` is not in a fresh checkout, and the chosen snapshot is
then recorded at its shipped copy, which no scan lists either).

Writes ``docs/results/regimes.json`` (key ``policies``, each with the registered studies run
on it, matched by file hash: checkpoint_sha256, seeds, tasks and comparisons as in the study's
report; other keys are kept), ``docs/results/regimes.md`` and
``docs/results/temperature_vs_training.png``.

Usage::

    python scripts/regimes.py                       # the ten-task snapshots and every fine-tune one
    python scripts/regimes.py --finetune runs/overconfident --finetune-from 6000
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from uatorchrl.calibration.calibrate import calibrate
from uatorchrl.config import CalibrateConfig, load_config
from uatorchrl.evaluation.store import sha256_file
from uatorchrl.machine import machine_summary
from uatorchrl.studies.regimes import calibration_summary, studies_of, temperature_figure

ROOT = Path(__file__).resolve().parents[1]
STUDY_TASKS = ["PickCube-v1", "PushCube-v1", "PullCube-v1", "StackCube-v1", "LiftPegUpright-v1",
               "PlaceSphere-v1", "PullCubeTool-v1", "StackPyramid-v1"]  # fmt: skip
STUDIES = [  # the registered studies' reports; each joins the policy it ran (by file hash)
    "docs/results/study.json", "docs/results/distractors/study.json",
    "docs/results/tuned_study.json", "docs/results/overconfident_study.json",
    "docs/results/long_study.json",
]  # fmt: skip
BASE = [  # the ten-task run's snapshots (batch 8, augmentation on)
    ("ten_task_step1500", 1500, "checkpoints/ten_task/policy_step1500.pt"),
    ("ten_task_step3000", 3000, "checkpoints/ten_task/policy_step3000.pt"),
    ("ten_task", 6000, "checkpoints/ten_task/policy.pt"),
    # its extension by a warm restart (the fifth study), once `run_study.sh long_choose` ran
    ("ten_task_long_step9000", 9000, "checkpoints/ten_task_long/policy_step9000.pt"),
    ("ten_task_long", 12000, "checkpoints/ten_task_long/policy.pt"),
]


def _finetune(folder: Path, start: int) -> list[tuple[str, int, str]]:
    """A fine-tuning run's exported snapshots and final policy, in step order."""
    import torch

    found = {}
    for p in folder.glob("policy_step*.pt"):
        found[int(re.fullmatch(r"policy_step(\d+)", p.stem).group(1))] = p
    if (folder / "policy.pt").is_file():  # the final policy: the step its run ended at
        ckpt = torch.load(folder / "checkpoint.pt", map_location="cpu", weights_only=False)
        if int(ckpt["step"]) == int(ckpt["args"]["steps"]):  # else policy.pt is an older leg's
            found.setdefault(int(ckpt["step"]), folder / "policy.pt")
    return [(f"{folder.name}_step{s}", start + s, str(found[s].relative_to(ROOT)))
            for s in sorted(found)]  # fmt: skip


def _unlisted(old: dict, listed: set[str], out_root: Path) -> list[tuple[str, str, int, str, str]]:
    """The policies of an earlier ``regimes.json`` that this run's scan does not list but whose
    shared calibration is on disk: ``(run, name, steps, checkpoint, sha256)``, to be read again,
    not dropped. Such a policy's file is gone (a fine-tuning run's snapshot lives in ``runs/``,
    which a fresh checkout lacks) or is the chosen snapshot's shipped copy, which the earlier
    run recorded in its place (``checkpoints/overconfident/policy.pt``) and no scan lists.

    Example:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp())
        >>> for name in ("ft_step300", "ft_step600"):
        ...     (out / name / "shared").mkdir(parents=True)
        ...     _ = (out / name / "shared" / "calibration.json").write_text("[]")
        >>> shipped = out / "policy.pt"  # ft_step600's shipped copy: the file is there
        >>> _ = shipped.write_bytes(b"")
        >>> old = {"policies": [{"name": "ft_step300", "run": "fine-tune", "training_steps": 6300,
        ...     "checkpoint": "runs/ft/policy_step300.pt", "checkpoint_sha256": "ab"},
        ...     {"name": "ft_step600", "run": "fine-tune", "training_steps": 6600,
        ...     "checkpoint": str(shipped), "checkpoint_sha256": "ef"},
        ...     {"name": "ft_step900", "run": "fine-tune", "training_steps": 6900,
        ...     "checkpoint": "runs/ft/policy_step900.pt", "checkpoint_sha256": "cd"}]}
        >>> # ft_step900 has no calibration left: nothing to read
        >>> [p[1] for p in _unlisted(old, set(), out)]
        ['ft_step300', 'ft_step600']
        >>> [p[1] for p in _unlisted(old, {"ft_step300", "ft_step600"}, out)]  # listed: scanned
        []
    """
    return [
        (p["run"], p["name"], p["training_steps"], p["checkpoint"], p["checkpoint_sha256"])
        for p in old.get("policies", [])
        if p["name"] not in listed
        and (out_root / p["name"] / "shared" / "calibration.json").is_file()
    ]


def _calibrated(name: str, checkpoint: str, per_head: bool, out_root: Path) -> Path:
    out = out_root / name / ("per_head" if per_head else "shared")
    if not (out / "calibration.json").is_file():
        over = [f"checkpoint={ROOT / checkpoint}", f"out={out}", f"per_head={per_head}",
                "plots=false", "threads=2"]  # fmt: skip
        calibrate(load_config(CalibrateConfig, overrides=over))
    return out


def _table(policies: list[dict]) -> str:
    lines = [
        "# Temperatures per policy and task",
        "",
        "Written by `python scripts/regimes.py` from each policy's `uatorchrl calibrate` runs on "
        "the 25 calib demos per task (shared T; per head where that calibration ran). NLL of the "
        "joint action in nats; ECE of the translation head, 15 bins; intervals: 95 % episode "
        "bootstrap (2,000 resamples); the ECE is biased upwards on 75-200 keyframes and "
        "resampling adds that bias again, so a nearly calibrated head's interval can lie above "
        "its point estimate. Summary and figure: [the results page](../results.md).",
        "",
        "| policy | steps | task | T shared | T per head (tr / rot / grip / coll) | joint NLL "
        "before [95% CI] | after [95% CI] | translation ECE before [95% CI] | after [95% CI] |",
        "|---|---:|---|---:|---|---|---|---|---|",
    ]

    def ci(v, c):
        return (
            "—" if v is None else f"{v:.3f}" + ("" if c is None else f" [{c[0]:.3f}, {c[1]:.3f}]")
        )

    for p in policies:
        for task in STUDY_TASKS:
            e = p["calibration"]["tasks"][task]
            ph = e["temperature_per_head"]
            heads = "—" if ph is None else " / ".join(f"{ph[h]:.2f}" for h in
                                                      ("translation", "rotation", "gripper", "collision"))  # fmt: skip
            lines.append(
                f"| {p['name']} | {p['training_steps']} | {task.removesuffix('-v1')} | "
                f"{e['temperature']:.2f} | {heads} | {ci(e['nll_before'], e['nll_before_ci95'])} | "
                f"{ci(e['nll_after'], e['nll_after_ci95'])} | "
                f"{ci(e['ece_before'], e['ece_before_ci95'])} | {ci(e['ece_after'], e['ece_after_ci95'])} |"
            )  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--finetune", nargs="*", default=["runs/overconfident"],
                   help="fine-tuning run folders (their policy_step<N>.pt snapshots)")  # fmt: skip
    p.add_argument("--finetune-from", type=int, default=6000,
                   help="the steps of the policy they were fine-tuned from")  # fmt: skip
    p.add_argument("--chosen", default="checkpoints/overconfident",
                   help="the shipped over-confident policy's folder: its snapshot's per-head "
                   "temperatures are read from <chosen>/calibration/per_head")  # fmt: skip
    p.add_argument("--shared-only", action="store_true",
                   help="no new per-head calibrations (those already there are read)")  # fmt: skip
    p.add_argument("--studies", nargs="*", default=STUDIES,
                   help="study reports (`uatorchrl study`) to attach to the policy they ran")  # fmt: skip
    p.add_argument("--out", default="outputs/ten_task/regimes")
    p.add_argument("--results", default="docs/results/regimes.json")
    a = p.parse_args()
    todo = [("ten-task run", *b) for b in BASE if (ROOT / b[2]).is_file()]
    for folder in a.finetune:
        todo += [("fine-tune", *f) for f in _finetune(ROOT / folder, a.finetune_from)]
    results = ROOT / a.results
    doc = json.loads(results.read_text()) if results.is_file() else {}
    todo = [(*t, None) for t in todo]
    todo += _unlisted(doc, {t[1] for t in todo}, ROOT / a.out)  # read from their calibration
    todo.sort(key=lambda t: (t[0] == "fine-tune", t[2]))
    chosen = ROOT / a.chosen / "policy.pt"
    chosen_sha = sha256_file(chosen) if chosen.is_file() else None
    policies = []
    for run, name, steps, ckpt, sha in todo:
        shared = _calibrated(name, ckpt, False, ROOT / a.out)
        sha = sha or sha256_file(ROOT / ckpt)
        if sha == chosen_sha:  # the shipped copy outlives the run folder it came from
            ckpt = str(chosen.relative_to(ROOT))
        done = (ROOT / a.out / name / "per_head" / "calibration.json").is_file()
        if run != "fine-tune" and (done or not a.shared_only):
            heads = _calibrated(name, ckpt, True, ROOT / a.out)
        elif sha == chosen_sha:  # per head for the chosen snapshot only (12 min a calibration)
            heads = ROOT / a.chosen / "calibration" / "per_head"
            heads = heads if (heads / "calibration.json").is_file() else None
        else:
            heads = None
        summary = calibration_summary(shared, heads, tasks=STUDY_TASKS)
        policies.append({
            "name": name, "run": run, "training_steps": steps, "checkpoint": ckpt,
            "checkpoint_sha256": sha, "calibration": summary,
            # keyed by the report's path as given (relative to the project), not this machine's
            "studies": {r: v for r in a.studies
                        for v in studies_of(sha, [ROOT / r]).values()},
        })  # fmt: skip
        c = summary["tasks_above"]
        print(f"{name}: median T {summary['median_temperature']:.3f}, T > {c['threshold']} on "
              f"{c['count']} of {c['of']} study tasks")  # fmt: skip
    doc.update({"study_tasks": STUDY_TASKS, "policies": policies, "machine": machine_summary()})
    results.write_text(json.dumps(doc, indent=1) + "\n")
    results.with_suffix(".md").write_text(_table(policies) + "\n")
    # the fine-tune's series starts at the policy it was fine-tuned from
    start = [dict(p, run="fine-tune") for p in policies
             if p["run"] != "fine-tune" and p["training_steps"] == a.finetune_from]  # fmt: skip
    drawn = policies + (start if any(p["run"] == "fine-tune" for p in policies) else [])
    fig = temperature_figure(drawn, results.parent / "temperature_vs_training.png",
                             tasks=STUDY_TASKS, title="Fitted temperature against training "
                             "(T > 1: over-confident)\ndashed: the fine-tune on 10 demos per "
                             "task without augmentation")  # fmt: skip
    print(f"-> {results}, {fig}")


if __name__ == "__main__":
    main()
