"""Know before you fail: the probability that the episode will fail, updated at every keyframe.

:class:`SuccessPredictor` is a TensorDict module that runs after
:class:`~uatorchrl.modules.signals.UncertaintySignals`. From the current keyframe's uncertainty
signals (``("signals", ...)``: max probability, entropy, each head's confidence, raw and
``calibrated/``; the selector's ``"neighbourhood_score"``; how far it moved the voxel) and the
keyframe index, it writes ``"risk"`` = P(the episode fails) and ``"success_probability"`` =
1 - risk, ``[*B]`` float32.

The model is a logistic regression on standardised features, optionally followed by an
isotonic recalibration of its probabilities, fitted with scikit-learn on the keyframe logs of
calibration rollouts (``<out>/keyframes.jsonl``, one row per keyframe; each row labelled with
its episode's success):

* :func:`feature_set` names the features of an ablation (max probability vs neighbourhood score
  vs entropy; raw vs calibrated; translation only vs all heads), :data:`SIGNAL_FEATURES` lists
  them all (the keyframe log's column names);
* :func:`success_dataset` turns keyframe rows and episode rows into ``X``, labels and episode
  groups; :func:`fit_success_predictor` fits a :class:`SuccessModel`;
  :func:`save_success_model` / :func:`load_success_model` write and read it as JSON
  (coefficients, feature names, scaler statistics, isotonic knots; no pickle);
* :func:`auroc` (with an episode-level bootstrap interval), :func:`success_reliability` (ECE and
  reliability bins of P(success)) and :func:`episode_risk` judge it.

**Memoryless by design.** The module scores the current keyframe only: its features are that
keyframe's signals and its index, and it keeps no state between calls (so it runs unchanged in
batched and multi-worker collectors). A running aggregate is a choice of the *decision rule*,
not of the module: "stop at the first keyframe whose risk exceeds lambda" is the same rule as
"stop when the running maximum of the risk exceeds lambda", and :func:`episode_risk` computes
that maximum (or the first keyframe's risk, for a decision taken before the robot moves) from
logged risks. The same per-keyframe rows fit the model and feed those aggregates.

By default every keyframe row weighs the same in the fit (``weighting="keyframe"``): a row of
keyframe k is a sample of the episodes still running at k, which is the population that
P(success | this keyframe's signals, k) is about. Weighing each episode 1 instead, spread over its
rows (``weighting="episode"``), gives a short episode's rows more weight than a long one's; as
successful episodes are the short ones, it pushes P(success) up: on the ten-task study's 1,200
test episodes (success rate 0.367; model fitted on 200 calib rollouts) the mean P(success) at
the first keyframe was 0.655 with episode weights (ECE 0.288) and 0.467 with keyframe weights
(ECE 0.100), at about the same AUROC (0.576 and 0.570). Keyframe weights do not remove the
shift entirely (the model is linear in the keyframe index): ``isotonic=True`` reduces it further.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> model = SuccessModel(features=("max_prob", "keyframe"), mean=[0.5, 2.0], scale=[0.25, 1.0],
    ...                      coef=[2.0, -0.5], intercept=0.0)
    >>> td = TensorDict({"signals": {"max_prob": torch.tensor([0.5, 0.75])},
    ...                  "step_count": torch.tensor([[2], [2]])}, batch_size=[2])
    >>> out = SuccessPredictor(model)(td)
    >>> out["success_probability"], out["risk"]  # sigmoid(2 * (x - 0.5) / 0.25)
    (tensor([0.5000, 0.8808]), tensor([0.5000, 0.1192]))
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

from uatorchrl.heads import HEADS, check_head

if TYPE_CHECKING:  # imported lazily at run time: the module does not need the calibration code
    from uatorchrl.metrics import BinStats

__all__ = [
    "EPISODE_KEYS",
    "SIGNAL_FEATURES",
    "AurocResult",
    "SuccessDataset",
    "SuccessModel",
    "SuccessPredictor",
    "auroc",
    "episode_risk",
    "feature_set",
    "fit_success_predictor",
    "load_success_model",
    "save_success_model",
    "success_dataset",
    "success_reliability",
]

FILE_FORMAT = "uatorchrl-success-predictor"
FILE_VERSION = 1

EPISODE_KEYS: tuple[str, ...] = ("task", "strategy", "seed", "fingerprint")
"""What ties a keyframe row to its episode row (the tag
:func:`~uatorchrl.evaluation.store.read_keyframes` matches on)."""

KEYFRAME = "keyframe"
"""The feature name of the keyframe index (0 at the first keyframe)."""

SIGNAL_FEATURES: tuple[str, ...] = (
    "max_prob",
    "entropy",
    *(f"confidence/{h}" for h in HEADS),
    "calibrated/max_prob",
    "calibrated/entropy",
    *(f"calibrated/confidence/{h}" for h in HEADS),
    "neighbourhood_score",
    "moved_voxels",
    "moved_cm",
    KEYFRAME,
)
"""Every feature the keyframe log holds, by its column name (``/`` joins nested keys)."""

Signal = Literal["max_prob", "entropy", "neighbourhood_score"]
Weighting = Literal["episode", "keyframe"]


def feature_set(
    signal: Signal = "max_prob",
    *,
    calibrated: bool = False,
    heads: Sequence[str] = ("translation",),
    keyframe: bool = True,
) -> tuple[str, ...]:
    """The features of one ablation: a translation signal, other heads' confidences, the index.

    Args:
        signal: the translation heatmap's signal: ``"max_prob"``, ``"entropy"`` or
            ``"neighbourhood_score"`` (the selector's score of the chosen voxel; it has one
            version only, computed on whatever logits the selector read).
        calibrated: read the temperature-scaled versions (``calibrated/...``).
        heads: ``("translation",)`` or more heads; each other head adds its confidence.
        keyframe: add the keyframe index.

    Raises:
        ValueError: an unknown signal or head, or ``heads`` without ``"translation"``.

    Examples:
        >>> feature_set("entropy", calibrated=True, heads=("translation", "gripper"))
        ('calibrated/entropy', 'calibrated/confidence/gripper', 'keyframe')
        >>> feature_set("neighbourhood_score", keyframe=False)
        ('neighbourhood_score',)
    """
    if signal not in ("max_prob", "entropy", "neighbourhood_score"):
        raise ValueError(
            f"unknown signal {signal!r}; use 'max_prob', 'entropy' or 'neighbourhood_score'"
        )
    heads = [heads] if isinstance(heads, str) else list(heads)
    for h in heads:
        check_head(h)
    if "translation" not in heads:
        raise ValueError(
            f"heads must include 'translation' (its signal is the one the ablation varies), "
            f"got {heads}; e.g. heads=('translation',) or heads={HEADS}"
        )
    prefix = "calibrated/" if calibrated else ""
    first = signal if signal == "neighbourhood_score" else prefix + signal
    others = [f"{prefix}confidence/{h}" for h in HEADS if h in heads and h != "translation"]
    return (first, *others, *((KEYFRAME,) if keyframe else ()))


# ---------------------------------------------------------------------------------------------
# Rows -> X, labels, groups
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SuccessDataset:
    """Per-keyframe features labelled with their episode's outcome (:func:`success_dataset`).

    Attributes:
        X: ``[N, F]`` float64 features, one row per keyframe.
        success: ``[N]`` int64, 1 if the row's episode succeeded.
        groups: ``[N]`` int64 episode index of each row (into ``episodes``).
        keyframe: ``[N]`` int64 keyframe index of each row.
        features: the ``F`` feature names.
        episodes: the episodes' ids ``(task, strategy, seed, fingerprint)``, in input order.
        episode_success: ``[E]`` int64 outcome of each episode.
    """

    X: np.ndarray
    success: np.ndarray
    groups: np.ndarray
    keyframe: np.ndarray
    features: tuple[str, ...]
    episodes: list[tuple]
    episode_success: np.ndarray

    @property
    def failed(self) -> np.ndarray:
        """``[N]`` bool, the row's episode failed."""
        return self.success == 0


def success_dataset(
    keyframes: Sequence[Mapping[str, Any]],
    episodes: Sequence[Mapping[str, Any]],
    features: Sequence[str],
) -> SuccessDataset:
    """Features of each keyframe row, labelled with its episode's success.

    Args:
        keyframes: keyframe rows (e.g. ``read_keyframes(out, rows)``), each tagged with
            :data:`EPISODE_KEYS` and holding ``"keyframe"`` and the features.
        episodes: episode rows (e.g. ``current_rows(run, read_episodes(out))``) with
            ``"success"``; only these episodes' keyframes are used.
        features: feature names (keyframe-log columns, e.g. :func:`feature_set`).

    Returns:
        The :class:`SuccessDataset` (episodes without keyframe rows are kept in ``episodes``
        and contribute no row).

    Raises:
        ValueError: no features, an episode without ``success``, a keyframe row of an episode
            not in ``episodes``, a feature missing or ``None`` in a row (e.g. a calibrated
            signal logged without a temperature file), no rows at all.

    Examples:
        >>> ep = {"task": "T", "strategy": "greedy", "seed": 1, "fingerprint": "f", "success": False}
        >>> kf = [{**ep, "keyframe": k, "max_prob": p} for k, p in ((0, 0.4), (1, 0.2))]
        >>> data = success_dataset(kf, [ep], ("max_prob", "keyframe"))
        >>> data.X.tolist(), data.success.tolist(), data.groups.tolist()
        ([[0.4, 0.0], [0.2, 1.0]], [0, 0], [0, 0])
    """
    features = tuple(features)
    if not features:
        raise ValueError("features is empty; pass column names, e.g. feature_set('max_prob')")
    index: dict[tuple, int] = {}
    outcome = []
    for e in episodes:
        eid = tuple(e.get(k) for k in EPISODE_KEYS)
        if "success" not in e:
            raise ValueError(f"episode {eid} has no 'success'; pass the episode rows of the log")
        index.setdefault(eid, len(index))
        if len(outcome) < len(index):
            outcome.append(int(bool(e["success"])))
    X, groups, frames = [], [], []
    for i, r in enumerate(keyframes):
        eid = tuple(r.get(k) for k in EPISODE_KEYS)
        if eid not in index:
            raise ValueError(
                f"keyframe row {i} belongs to episode {eid}, which is not among the episodes "
                "given; pass the same episodes to read_keyframes and here"
            )
        row = []
        for name in features:
            v = r.get(name)
            if v is None:
                present = sorted(k for k, x in r.items() if x is not None and k not in EPISODE_KEYS)
                raise ValueError(
                    f"keyframe row {i} (episode {eid}) has no value for feature {name!r}"
                    + (
                        " (calibrated signals are null without a temperature file)"
                        if name.startswith("calibrated/")
                        else ""
                    )
                    + f"; choose among the logged columns {present}"
                )
            row.append(float(v))
        X.append(row)
        groups.append(index[eid])
        frames.append(int(r.get(KEYFRAME, -1)))
    if not X:
        raise ValueError("no keyframe rows: the episodes given have no keyframe log")
    g = np.asarray(groups, dtype=np.int64)
    y = np.asarray(outcome, dtype=np.int64)
    return SuccessDataset(
        X=np.asarray(X, dtype=np.float64),
        success=y[g],
        groups=g,
        keyframe=np.asarray(frames, dtype=np.int64),
        features=features,
        episodes=list(index),
        episode_success=y,
    )


# ---------------------------------------------------------------------------------------------
# The model: logistic regression (+ isotonic), as plain numbers
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SuccessModel:
    """A fitted success predictor as plain numbers (what :func:`save_success_model` writes).

    ``P(success | x) = iso(sigmoid(intercept + coef . (x - mean) / scale))``, where ``iso`` is
    the isotonic map (linear interpolation between its knots, constant beyond them) or the
    identity.

    Attributes:
        features: the feature names, in column order.
        mean, scale: ``[F]`` standardisation (scikit-learn's ``StandardScaler``).
        coef: ``[F]`` logistic coefficients on standardised features.
        intercept: the logistic intercept.
        isotonic_x, isotonic_y: the isotonic knots, or ``None``.
        info: how it was fitted (C, weighting, rows, episodes, scikit-learn version, ...).

    Examples:
        >>> m = SuccessModel(("max_prob",), mean=[0.0], scale=[1.0], coef=[1.0], intercept=0.0)
        >>> m.success_probability([[0.0], [100.0]]).tolist()
        [0.5, 1.0]
    """

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    isotonic_x: np.ndarray | None = None
    isotonic_y: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        f = tuple(self.features)
        object.__setattr__(self, "features", f)
        for name in ("mean", "scale", "coef"):
            v = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (len(f),) or not np.isfinite(v).all():
                raise ValueError(
                    f"{name} must hold {len(f)} finite numbers (one per feature {f}), got {v.tolist()}"
                )
            object.__setattr__(self, name, v)
        if (self.scale <= 0).any():
            raise ValueError(f"scale must be > 0, got {self.scale.tolist()}")
        object.__setattr__(self, "intercept", float(self.intercept))
        if (self.isotonic_x is None) != (self.isotonic_y is None):
            raise ValueError("pass both isotonic_x and isotonic_y, or neither")
        if self.isotonic_x is not None:
            ix = np.asarray(self.isotonic_x, dtype=np.float64).reshape(-1)
            iy = np.asarray(self.isotonic_y, dtype=np.float64).reshape(-1)
            if ix.size == 0 or ix.shape != iy.shape or (np.diff(ix) < 0).any():
                raise ValueError("isotonic knots must be two equal-length lists, x ascending")
            object.__setattr__(self, "isotonic_x", ix)
            object.__setattr__(self, "isotonic_y", iy)

    def logistic_probability(self, X: Any) -> np.ndarray:
        """P(success) of the logistic regression alone, ``[N]`` for ``X [N, F]``."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(self.features):
            raise ValueError(
                f"X must be [N, {len(self.features)}] (features {self.features}), got {list(X.shape)}"
            )
        z = self.intercept + ((X - self.mean) / self.scale) @ self.coef
        return 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic sigmoid, without overflow

    def success_probability(self, X: Any) -> np.ndarray:
        """P(success), ``[N]`` for ``X [N, F]`` (isotonic map applied when fitted)."""
        p = self.logistic_probability(X)
        if self.isotonic_x is not None:
            p = np.interp(p, self.isotonic_x, self.isotonic_y)
        return p

    def to_dict(self) -> dict[str, Any]:
        """The JSON document :func:`save_success_model` writes."""
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "features": list(self.features),
            "scaler": {"mean": self.mean.tolist(), "scale": self.scale.tolist()},
            "logistic": {"coef": self.coef.tolist(), "intercept": self.intercept},
            "isotonic": None
            if self.isotonic_x is None
            else {"x": self.isotonic_x.tolist(), "y": self.isotonic_y.tolist()},
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "the document") -> SuccessModel:
        """Inverse of :meth:`to_dict`; ``source`` names the file in errors."""
        if not isinstance(d, Mapping) or d.get("format") != FILE_FORMAT:
            raise ValueError(
                f"{source} is not a success-predictor file (format "
                f"{d.get('format') if isinstance(d, Mapping) else None!r}, expected "
                f"{FILE_FORMAT!r}); write it with save_success_model"
            )
        if d.get("version") != FILE_VERSION:
            raise ValueError(
                f"{source} has version {d.get('version')!r}; this uatorchrl reads version "
                f"{FILE_VERSION}: refit and save it again"
            )
        try:
            iso = d["isotonic"]
            return cls(
                features=tuple(d["features"]),
                mean=d["scaler"]["mean"],
                scale=d["scaler"]["scale"],
                coef=d["logistic"]["coef"],
                intercept=d["logistic"]["intercept"],
                isotonic_x=None if iso is None else iso["x"],
                isotonic_y=None if iso is None else iso["y"],
                info=dict(d.get("info") or {}),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(
                f"{source} is malformed ({err}); write it with save_success_model"
            ) from err


def save_success_model(model: SuccessModel, path: str | os.PathLike) -> Path:
    """Write ``model`` as JSON (atomic); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(model.to_dict(), indent=1, allow_nan=False))
    os.replace(tmp, path)
    return path


def load_success_model(path: str | os.PathLike) -> SuccessModel:
    """Read a file written by :func:`save_success_model`.

    Raises:
        FileNotFoundError: no such file (the message names the function that writes it).
        ValueError: not valid JSON, another format or version, or malformed fields.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"no success-predictor file at {path}; fit one with fit_success_predictor and "
            "write it with save_success_model"
        )
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path} is not valid JSON ({err}); write it with save_success_model"
        ) from err
    return SuccessModel.from_dict(d, source=str(path))


def _weights(groups: np.ndarray, weighting: str) -> np.ndarray:
    if weighting == "keyframe":
        return np.ones(groups.shape[0])
    if weighting != "episode":
        raise ValueError(f"unknown weighting {weighting!r}; use 'episode' or 'keyframe'")
    _, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    # each episode weighs N / E in total: the same overall weight as one per row, so C means
    # the same regularisation under both weightings
    return groups.shape[0] / (counts.size * counts[inverse])


def fit_success_predictor(
    data: SuccessDataset,
    *,
    C: float = 1.0,
    isotonic: bool = False,
    folds: int = 5,
    weighting: Weighting = "keyframe",
    max_iter: int = 1000,
) -> SuccessModel:
    """Fit P(success | a keyframe's features) with scikit-learn.

    ``StandardScaler`` then ``LogisticRegression(C=C)`` (L2, lbfgs) on every row. With
    ``isotonic=True`` its probabilities are recalibrated by an ``IsotonicRegression`` fitted on
    out-of-fold probabilities: ``GroupKFold`` over episodes (``folds`` folds, every keyframe of
    an episode in the same fold), then applied to the full-data fit's probabilities: the
    procedure of ``CalibratedClassifierCV(method="isotonic", ensemble=False)``, on
    probabilities rather than the decision function, and without splitting episodes.

    Args:
        data: from :func:`success_dataset` (calibration rollouts).
        C: inverse L2 strength (``math.inf``: no penalty).
        isotonic: add the isotonic recalibration.
        folds: folds of the out-of-fold probabilities (``isotonic`` only).
        weighting: ``"keyframe"`` (each row weighs the same: the default, see the module
            docstring) or ``"episode"`` (each episode weighs the same, spread over its rows).
        max_iter: lbfgs iterations.

    Returns:
        The :class:`SuccessModel`.

    Raises:
        ValueError: every episode succeeded (or every one failed), bad ``C``/``folds``/
            ``weighting``, fewer episodes than 2 folds, a fold whose training part holds one
            outcome only.

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> x = rng.normal(size=(200, 1))
        >>> y = (rng.uniform(size=200) < 1 / (1 + np.exp(-2 * x[:, 0]))).astype(int)
        >>> data = SuccessDataset(X=x, success=y, groups=np.arange(200), keyframe=np.zeros(200, int),
        ...                       features=("max_prob",), episodes=list(range(200)), episode_success=y)
        >>> model = fit_success_predictor(data, C=math.inf)
        >>> bool(1.5 < model.coef[0] / model.scale[0] < 2.6)  # the true slope is 2
        True
    """
    from sklearn import __version__ as sklearn_version
    from sklearn.isotonic import IsotonicRegression
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold
    from sklearn.preprocessing import StandardScaler

    X, y, g = data.X, data.success, data.groups
    if np.unique(y).size < 2:
        what = "succeeded" if y[0] == 1 else "failed"
        raise ValueError(
            f"every calibration episode {what}: there is no outcome to tell apart; add rollouts "
            "where the policy both succeeds and fails"
        )
    if not (isinstance(C, (int, float)) and C > 0) or isinstance(C, bool):
        raise ValueError(f"C must be a number > 0 (math.inf: no penalty), got {C!r}")
    if not np.isfinite(X).all():
        raise ValueError("X holds NaN or inf; every feature must be a finite number")
    w = _weights(g, weighting)

    def fit(rows: np.ndarray) -> tuple[Any, Any]:
        scaler = StandardScaler().fit(X[rows])
        clf = LogisticRegression(C=C, max_iter=max_iter)
        clf.fit(scaler.transform(X[rows]), y[rows], sample_weight=w[rows])
        return scaler, clf

    scaler, clf = fit(np.arange(X.shape[0]))
    info: dict[str, Any] = {
        "C": C if math.isfinite(C) else "inf",
        "weighting": weighting,
        "isotonic": bool(isotonic),
        "n_rows": int(X.shape[0]),
        "n_episodes": int(np.unique(g).size),
        "episode_success_rate": float(data.episode_success.mean())
        if data.episode_success.size
        else None,
        "sklearn": sklearn_version,
        "converged": bool(clf.n_iter_.max() < max_iter),
    }
    iso_x = iso_y = None
    if isotonic:
        n_groups = int(np.unique(g).size)
        if isinstance(folds, bool) or not isinstance(folds, int) or folds < 2:
            raise ValueError(f"folds must be an integer >= 2, got {folds!r}")
        k = min(folds, n_groups)
        if k < 2:
            raise ValueError(f"isotonic recalibration needs at least 2 episodes, got {n_groups}")
        oof = np.empty(X.shape[0])
        for i, (train, test) in enumerate(GroupKFold(n_splits=k).split(X, y, g)):
            if np.unique(y[train]).size < 2:
                raise ValueError(
                    f"fold {i} of {k} trains on one outcome only; use fewer folds or more "
                    "episodes of each outcome"
                )
            s, c = fit(train)
            oof[test] = c.predict_proba(s.transform(X[test]))[:, 1]
        iso = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(
            oof, y, sample_weight=w
        )
        iso_x, iso_y = iso.X_thresholds_, iso.y_thresholds_
        info["folds"] = k
    return SuccessModel(
        features=data.features,
        mean=scaler.mean_,
        scale=scaler.scale_,
        coef=clf.coef_[0],
        intercept=float(clf.intercept_[0]),
        isotonic_x=iso_x,
        isotonic_y=iso_y,
        info=info,
    )


# ---------------------------------------------------------------------------------------------
# The module
# ---------------------------------------------------------------------------------------------


def _default_key(name: str, keyframe_key: NestedKey) -> NestedKey:
    if name == KEYFRAME:
        return unravel_key(keyframe_key)
    if name == "neighbourhood_score":
        return "neighbourhood_score"
    return ("signals", *name.split("/"))


class SuccessPredictor(TensorDictModuleBase):
    """Writes P(failure) and P(success) of the episode from the current keyframe's signals.

    Reads one key per feature of ``model`` (``"max_prob"`` -> ``("signals", "max_prob")``,
    ``"calibrated/confidence/rotation"`` -> ``("signals", "calibrated", "confidence",
    "rotation")``, ``"neighbourhood_score"`` -> ``"neighbourhood_score"``, ``"keyframe"`` ->
    ``keyframe_key``), each ``[*B]`` (or ``[*B, 1]``); writes ``risk_key`` and
    ``success_key``, ``[*B]`` float32. Memoryless: see the module docstring.

    Args:
        model: the fitted :class:`SuccessModel` (e.g. :func:`load_success_model`).
        keys: ``{feature: key}`` overrides of where features are read.
        keyframe_key: the keyframe index, 0 at the first keyframe: by default ``"step_count"``,
            what ``torchrl.envs.transforms.StepCounter`` writes (``TransformedEnv(env,
            StepCounter())``).
        risk_key, success_key: where the probabilities go.

    Examples:
        >>> m = SuccessModel(("neighbourhood_score",), mean=[0.0], scale=[1.0], coef=[0.0], intercept=0.0)
        >>> SuccessPredictor(m).in_keys, SuccessPredictor(m).out_keys
        (['neighbourhood_score'], ['risk', 'success_probability'])
    """

    def __init__(
        self,
        model: SuccessModel,
        *,
        keys: Mapping[str, NestedKey] | None = None,
        keyframe_key: NestedKey = "step_count",
        risk_key: NestedKey = "risk",
        success_key: NestedKey = "success_probability",
    ) -> None:
        super().__init__()
        if not isinstance(model, SuccessModel):
            raise ValueError(
                f"model must be a SuccessModel, got {type(model).__name__}; fit one with "
                "fit_success_predictor or read one with load_success_model"
            )
        keys = dict(keys or {})
        unknown = [k for k in keys if k not in model.features]
        if unknown:
            raise ValueError(
                f"keys names features {unknown} the model lacks; its features: {model.features}"
            )
        self.model = model
        self.in_keys = [
            unravel_key(keys[n]) if n in keys else _default_key(n, keyframe_key)
            for n in model.features
        ]
        self.out_keys = [unravel_key(risk_key), unravel_key(success_key)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tuple(tensordict.batch_size)
        n = math.prod(batch)
        cols = []
        for name, key in zip(self.model.features, self.in_keys):
            x = tensordict.get(key)
            if x.numel() != n:
                raise ValueError(
                    f"feature {name!r} at {key} has shape {tuple(x.shape)}, expected one value "
                    f"per batch element {batch}"
                )
            cols.append(x.detach().reshape(n).double().cpu())
        X = torch.stack(cols, -1)
        if torch.isnan(X).any():
            bad = [nm for nm, c in zip(self.model.features, cols) if torch.isnan(c).any()]
            raise ValueError(
                f"features {bad} are NaN (a calibrated signal without a TemperatureScaler?); "
                "give make_policy a scaler or use a model fitted on raw signals"
            )
        p = torch.from_numpy(self.model.success_probability(X.numpy())).float().reshape(batch)
        p = p.to(tensordict.get(self.in_keys[0]).device)
        tensordict.set(self.out_keys[0], 1.0 - p)
        tensordict.set(self.out_keys[1], p)
        return tensordict


# ---------------------------------------------------------------------------------------------
# Judging it: episode aggregates, AUROC with an episode bootstrap, reliability
# ---------------------------------------------------------------------------------------------


def episode_risk(
    risk: Any,
    groups: Any,
    keyframe: Any = None,
    how: Literal["max", "first", "last", "mean"] = "max",
) -> np.ndarray:
    """One risk per episode from per-keyframe risks, ``[E]`` indexed by ``groups``.

    ``"max"``: the largest risk over its keyframes (a stop-at-first-alarm rule at ``lambda``
    accepts exactly the episodes whose max is ``<= lambda``); ``"first"``: the first keyframe's
    (a decision before acting); ``"last"``; ``"mean"``. Rows are ordered by ``keyframe`` when
    given, else taken in order.

    Examples:
        >>> episode_risk([0.1, 0.5, 0.2, 0.3], [0, 0, 1, 1]).tolist()
        [0.5, 0.3]
        >>> episode_risk([0.1, 0.5, 0.2, 0.3], [0, 0, 1, 1], keyframe=[1, 0, 0, 1], how="first").tolist()
        [0.5, 0.2]
    """
    r = np.asarray(risk, dtype=np.float64).reshape(-1)
    g = np.asarray(groups).reshape(-1)
    if r.shape != g.shape or r.size == 0:
        raise ValueError(
            f"risk ({r.size}) and groups ({g.size}) must be non-empty and of one length"
        )
    if g.dtype.kind not in "iu" or g.min() < 0:
        raise ValueError("groups must hold episode indices >= 0 (SuccessDataset.groups)")
    frame = np.arange(r.size) if keyframe is None else np.asarray(keyframe).reshape(-1)
    if frame.shape != r.shape:
        raise ValueError(f"keyframe holds {frame.size} entries, risk {r.size}: one per row")
    order = np.lexsort((frame, g))  # by episode, then keyframe
    n_e = int(g.max()) + 1
    out = np.full(n_e, np.nan)
    if how == "max":
        np.fmax.at(out, g, r)
    elif how == "mean":
        out = np.bincount(g, weights=r, minlength=n_e) / np.maximum(
            np.bincount(g, minlength=n_e), 1
        )
        out[np.bincount(g, minlength=n_e) == 0] = np.nan
    elif how in ("first", "last"):
        seq = order if how == "first" else order[::-1]
        # order is sorted by episode (stable within it): an episode's first row in seq is the one
        _, at = np.unique(g[seq], return_index=True)
        out[g[seq][at]] = r[seq][at]
    else:
        raise ValueError(f"unknown how {how!r}; use 'max', 'first', 'last' or 'mean'")
    return out


@dataclass(frozen=True)
class AurocResult:
    """The AUROC of :func:`auroc` and its bootstrap interval.

    Attributes:
        auroc: the full-sample AUROC.
        lo, hi: the percentile interval at ``level`` from the episode bootstrap.
        level: the interval's coverage (e.g. 0.95).
        n_rows, n_episodes: rows scored and episodes they come from.
        n_boot: resamples drawn; ``n_undefined`` of them held one class only and were dropped.
    """

    auroc: float
    lo: float
    hi: float
    level: float
    n_rows: int
    n_episodes: int
    n_boot: int
    n_undefined: int


def _weighted_auc(
    inverse: np.ndarray, n_unique: int, pos: np.ndarray, W: np.ndarray, ep: np.ndarray
) -> np.ndarray:
    """AUROC with ties counted 1/2 for each row of episode weights ``W [B, E]``."""
    n_e = W.shape[1]
    cell = ep * n_unique + inverse
    cpos = (
        np.bincount(cell[pos], minlength=n_e * n_unique).reshape(n_e, n_unique).astype(np.float64)
    )
    cneg = (
        np.bincount(cell[~pos], minlength=n_e * n_unique).reshape(n_e, n_unique).astype(np.float64)
    )
    P, N = W @ cpos, W @ cneg  # [B, U] weighted counts per distinct score
    below = np.cumsum(N, axis=1) - N  # negatives strictly below each score
    num = (P * (below + 0.5 * N)).sum(1)
    den = P.sum(1) * N.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def auroc(
    score: Any,
    positive: Any,
    groups: Any = None,
    *,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> AurocResult:
    """AUROC of ``score`` for ``positive``, with a percentile interval from an episode bootstrap.

    Pass ``(risk, failed)`` or ``(success_probability, success)``: the two give the same AUROC.
    Ties count 1/2 (as ``sklearn.metrics.roc_auc_score``). Each resample draws ``E`` episodes
    with replacement (``numpy.random.default_rng(seed).integers(0, E, size=(n_boot, E))``, as
    :func:`~uatorchrl.calibration.cross_validation.bootstrap_ece`) and takes all rows of each,
    so correlated keyframes of one episode stay together; resamples with one class only are
    dropped (``n_undefined``).

    Args:
        score: ``[N]`` scores (higher = more likely positive).
        positive: ``[N]`` bool / 0-1 labels.
        groups: ``[N]`` episode id of each row (any hashable values); default: each row its own.
        n_boot: resamples (0: no interval, ``lo = hi = nan``).
        seed: the bootstrap's seed.
        level: the interval's coverage, in ``(0, 1)``.

    Raises:
        ValueError: mismatched or empty inputs, NaN scores, labels not 0/1, one class only,
            bad ``n_boot`` or ``level``.

    Examples:
        >>> res = auroc([0.9, 0.8, 0.3, 0.1, 0.7], [1, 1, 0, 0, 0], groups=[0, 0, 1, 1, 2], n_boot=200)
        >>> round(res.auroc, 4), res.n_episodes, bool(res.lo <= res.auroc <= res.hi)
        (1.0, 3, True)
    """
    s = np.asarray(score, dtype=np.float64).reshape(-1)
    y = np.asarray(positive).reshape(-1)
    if s.size == 0 or s.shape != y.shape:
        raise ValueError(
            f"score ({s.size}) and positive ({y.size}) must be non-empty and of one length"
        )
    if np.isnan(s).any():
        raise ValueError("score holds NaN values")
    if y.dtype != bool:
        if not np.isin(y, (0, 1)).all():
            raise ValueError("positive must be bool or 0/1")
        y = y.astype(bool)
    if y.all() or not y.any():
        raise ValueError("positive holds one class only: the AUROC needs positives and negatives")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 0:
        raise ValueError(f"n_boot must be an integer >= 0, got {n_boot!r}")
    if not (isinstance(level, float) and 0.0 < level < 1.0):
        raise ValueError(f"level must be a float in (0, 1), got {level!r}")
    if groups is None:
        ep = np.arange(s.size)
    else:
        g = np.asarray(groups).reshape(-1)
        if g.shape != s.shape:
            raise ValueError(
                f"groups holds {g.size} entries, score {s.size}: one episode id per row"
            )
        _, ep = np.unique(g, return_inverse=True)
        ep = ep.reshape(-1)
    n_e = int(ep.max()) + 1
    _, inverse = np.unique(s, return_inverse=True)
    inverse = inverse.reshape(-1)
    n_u = int(inverse.max()) + 1
    point = float(_weighted_auc(inverse, n_u, y, np.ones((1, n_e)), ep)[0])
    lo = hi = math.nan
    n_undef = 0
    if n_boot:
        draws = np.random.default_rng(seed).integers(0, n_e, size=(n_boot, n_e))
        aucs = []
        for start in range(0, n_boot, 256):  # [256, E] weights at a time: memory stays small
            d = draws[start : start + 256]
            W = np.zeros((d.shape[0], n_e))
            np.add.at(W, (np.arange(d.shape[0])[:, None], d), 1.0)
            aucs.append(_weighted_auc(inverse, n_u, y, W, ep))
        a = np.concatenate(aucs)
        n_undef = int(np.isnan(a).sum())
        if n_undef < n_boot:
            tail = 100.0 * (1.0 - level) / 2.0
            lo, hi = (float(v) for v in np.nanpercentile(a, [tail, 100.0 - tail]))
    return AurocResult(point, lo, hi, float(level), int(s.size), n_e, int(n_boot), n_undef)


def success_reliability(p_success: Any, success: Any, n_bins: int = 10) -> BinStats:
    """Reliability bins and ECE of predicted P(success) against outcomes.

    :func:`~uatorchrl.metrics.calibration_bins` with ``confidence = P(success)`` and
    ``correct = success`` (equal-width, right-closed bins): per bin, the mean predicted
    probability against the observed success rate; draw it with
    :func:`~uatorchrl.calibration.reliability.plot_reliability_diagram`.

    Examples:
        >>> stats = success_reliability([0.2, 0.2, 0.9, 0.9], [0, 1, 1, 1], n_bins=5)
        >>> round(stats.ece, 4)  # bin (0, 0.2]: 0.5 vs 0.2; bin (0.8, 1]: 1 vs 0.9
        0.2
    """
    from uatorchrl.metrics import calibration_bins

    p = torch.as_tensor(np.asarray(p_success, dtype=np.float64))
    y = torch.as_tensor(np.asarray(success).astype(bool))
    return calibration_bins(p, y, n_bins)
