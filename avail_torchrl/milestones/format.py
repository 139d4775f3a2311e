"""The milestone-set format: how a user defines an AVAIL task without writing code.

A milestone set is a folder a person can make with a camera and a text editor
(paper, Definition "Milestones graph": K sets of outcome images plus, for each, the
milestone to practise once it succeeds)::

    my_task/
      graph.yaml
      grasp/cam0/0000.png  grasp/cam0/0001.png ...
      grasp/cam1/0000.png  ...
      grasp/states.npy            # optional, (N, D) proprioceptive states aligned with the images
      flipup/cam0/...             # one folder per milestone, one sub-folder per camera
      labels/dropped/cam0/...     # optional extra labelled states for the task predictor

``graph.yaml``::

    milestones:
      - name: grasp
        next: flipup        # the milestone to practise after grasp succeeds (an edge)
        horizon: 100        # segment length T (optional, default 100)
      - name: flipup
        next: grasp
    cameras: [cam0, cam1]   # optional: default, the camera folders found
    labels:                 # optional: states labelled with the milestone to practise from them
      - dir: labels/dropped
        next: grasp

Images are RGB PNGs, all of one size. :func:`load_milestone_set` validates the whole set
before returning anything: a bad set raises :class:`MilestoneSetError` whose message
names every file or milestone at fault, and nothing is half-loaded.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml
from tensordict import TensorDict

GRAPH_FILE = "graph.yaml"
STATES_FILE = "states.npy"
DEFAULT_HORIZON = 100
MILESTONE_KEY = "milestone"
NEXT_MILESTONE_KEY = "next_milestone"
STATE_KEY = "state"


class MilestoneSetError(ValueError):
    """A milestone set that cannot be used; the message names each culprit."""

    def __init__(self, root: str | os.PathLike, problems: Sequence[str]) -> None:
        self.root = Path(root)
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid milestone set {self.root}:\n{lines}")


@dataclass(frozen=True)
class Milestone:
    """One vertex of the milestone graph.

    Args:
        name: folder name of the milestone's examples.
        next: name of the milestone to practise after this one succeeds.
        horizon: segment length T in environment steps (paper: T=100).
    """

    name: str
    next: str
    horizon: int = DEFAULT_HORIZON


@dataclass(frozen=True)
class MilestoneGraph:
    """The milestones, in index order, and their "next" edges.

    Example:
        >>> g = MilestoneGraph((Milestone("grasp", "lift"), Milestone("lift", "grasp", 50)))
        >>> g.names, g.next_index.tolist(), g.horizons.tolist()
        (('grasp', 'lift'), [1, 0], [100, 50])
    """

    milestones: tuple[Milestone, ...]

    def __post_init__(self) -> None:
        problems = graph_problems(self.milestones)
        if problems:
            raise MilestoneSetError("<graph>", problems)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.milestones)

    @property
    def num_milestones(self) -> int:
        return len(self.milestones)

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def next_index(self) -> torch.Tensor:
        return torch.tensor([self.index(m.next) for m in self.milestones], dtype=torch.long)

    @property
    def horizons(self) -> torch.Tensor:
        return torch.tensor([m.horizon for m in self.milestones], dtype=torch.long)

    def to_yaml_dict(self) -> dict:
        return {
            "milestones": [
                {"name": m.name, "next": m.next, "horizon": m.horizon} for m in self.milestones
            ]
        }


def graph_problems(milestones: Sequence[Milestone], where: str = GRAPH_FILE) -> list[str]:
    """Everything wrong with a graph: duplicates, unknown edges, sinks, bad horizons."""
    problems = []
    names = [m.name for m in milestones]
    if not milestones:
        problems.append(f"{where}: no milestones defined")
    seen = set()
    for n in names:
        if n in seen:
            problems.append(f"{where}: duplicate milestone name '{n}'")
        seen.add(n)
    for m in milestones:
        if not isinstance(m.name, str) or not m.name or "/" in m.name or m.name.startswith("."):
            problems.append(f"{where}: milestone name {m.name!r} is not a valid folder name")
        if m.next is None or m.next == "":
            problems.append(
                f"{where}: milestone '{m.name}' has no 'next' milestone (a sink node: "
                "every milestone must say what to practise after it succeeds)"
            )
        elif m.next not in names:
            problems.append(
                f"{where}: milestone '{m.name}' has next '{m.next}', which is not a milestone "
                f"(known: {', '.join(map(str, names))})"
            )
        if isinstance(m.horizon, bool) or not isinstance(m.horizon, int) or m.horizon <= 0:
            problems.append(
                f"{where}: milestone '{m.name}' has horizon {m.horizon!r}; "
                "it must be a positive integer"
            )
    return problems


@dataclass
class MilestoneSet:
    """A loaded, validated milestone set.

    Attributes:
        root: the folder it was loaded from.
        graph: the milestones and their edges.
        cameras: camera keys, in ``graph.yaml`` order (or sorted folder order).
        image_shape: ``(H, W, 3)`` of every image.
        state_dim: length of the proprioceptive state, or ``None`` without ``states.npy``.
        examples: ``TensorDict[N]`` with one ``uint8 (H, W, 3)`` entry per camera, optional
            ``"state"`` (float32), ``"milestone"`` and ``"next_milestone"`` (int64).
        labelled: extra states labelled for the task predictor, same keys, ``milestone=-1``.
    """

    root: Path
    graph: MilestoneGraph
    cameras: tuple[str, ...]
    image_shape: tuple[int, int, int]
    state_dim: int | None
    examples: TensorDict
    labelled: TensorDict = field(default=None)

    def positives(self, milestone: int | str) -> TensorDict:
        """The examples of one milestone (VICE's positives for it)."""
        z = self.graph.index(milestone) if isinstance(milestone, str) else int(milestone)
        return self.examples[self.examples[MILESTONE_KEY] == z]

    def predictor_data(self) -> TensorDict:
        """Milestone examples labelled with their next milestone, plus the extra labels."""
        if self.labelled is None or self.labelled.numel() == 0:
            return self.examples.clone()
        return torch.cat([self.examples, self.labelled], 0)

    def counts(self) -> dict[str, int]:
        ms = self.examples[MILESTONE_KEY]
        return {n: int((ms == z).sum()) for z, n in enumerate(self.graph.names)}


# ----------------------------------------------------------------------------- reading


def _read_png(path: Path) -> np.ndarray | None:
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        return None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    # libpng reports truncated files only as a warning on some builds: the IEND chunk
    # is the reliable end-of-file marker of a complete PNG.
    if data.size < 12 or bytes(data[-8:-4]) != b"IEND":
        return None
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[-1] == 3:
        img = img[..., ::-1]  # OpenCV decodes to BGR
    elif img.shape[-1] == 4:
        img = img[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(img)


def _parse_graph(root: Path) -> tuple[dict, list[str]]:
    path = root / GRAPH_FILE
    if not path.is_file():
        return {}, [f"{path}: not found (every milestone set needs a {GRAPH_FILE})"]
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(err, "problem", None) or str(err)
        return {}, [f"{where}: YAML syntax error: {problem}"]
    if not isinstance(doc, dict) or not isinstance(doc.get("milestones"), list):
        return {}, [f"{path}: must be a mapping with a 'milestones' list"]
    return doc, []


def _milestones_from_doc(doc: dict, path: Path) -> tuple[list[Milestone], list[str]]:
    problems, milestones = [], []
    for i, entry in enumerate(doc["milestones"]):
        if not isinstance(entry, dict) or "name" not in entry:
            problems.append(f"{path}: milestones[{i}] must be a mapping with a 'name'")
            continue
        unknown = set(entry) - {"name", "next", "horizon"}
        if unknown:
            problems.append(
                f"{path}: milestone '{entry['name']}' has unknown field(s) {sorted(unknown)}"
            )
        milestones.append(
            Milestone(
                name=str(entry["name"]),
                next=None if entry.get("next") is None else str(entry["next"]),
                horizon=entry.get("horizon", DEFAULT_HORIZON),
            )
        )
    return milestones, problems + graph_problems(milestones, str(path))


class _GroupReader:
    """Reads one folder of per-camera PNGs (+ optional states.npy), collecting problems."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = problems
        self.image_shape: tuple[int, int, int] | None = None
        self.shape_source: Path | None = None

    def read(self, folder: Path, label: str, cameras: Sequence[str]) -> dict | None:
        if not folder.is_dir():
            self.problems.append(f"{label}: folder {folder} not found")
            return None
        out, counts = {}, {}
        for cam in cameras:
            cam_dir = folder / cam
            files = sorted(cam_dir.glob("*.png")) if cam_dir.is_dir() else []
            if not cam_dir.is_dir():
                self.problems.append(f"{label}: camera '{cam}' is missing ({cam_dir} not found)")
                continue
            if not files:
                self.problems.append(f"{label}: no images in {cam_dir}")
                continue
            counts[cam] = len(files)
            imgs = [self._check_image(f, label) for f in files]
            if all(img is not None for img in imgs):
                out[cam] = np.stack(imgs)
        if len(set(counts.values())) > 1:
            detail = ", ".join(f"{c}: {n}" for c, n in counts.items())
            self.problems.append(f"{label}: cameras hold different numbers of images ({detail})")
        states_path = folder / STATES_FILE
        if states_path.exists():
            out[STATE_KEY] = self._check_states(states_path, label, max(counts.values(), default=0))
        return out if len(out) >= len(cameras) else None

    def _check_image(self, path: Path, label: str) -> np.ndarray | None:
        img = _read_png(path)
        if img is None:
            self.problems.append(f"{label}: {path} is not a readable PNG (corrupt or truncated)")
            return None
        if img.shape[-1] != 3:
            self.problems.append(
                f"{label}: {path} has {img.shape[-1]} channel(s); milestone images must be RGB"
            )
            return None
        if self.image_shape is None:
            self.image_shape, self.shape_source = tuple(img.shape), path
        elif tuple(img.shape) != self.image_shape:
            self.problems.append(
                f"{label}: {path} is {img.shape[1]}x{img.shape[0]}, but {self.shape_source} "
                f"is {self.image_shape[1]}x{self.image_shape[0]}: all images must have one size"
            )
            return None
        return img

    def _check_states(self, path: Path, label: str, n_images: int) -> np.ndarray | None:
        try:
            states = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            self.problems.append(f"{label}: {path} is not a readable .npy file ({err})")
            return None
        if states.ndim != 2 or not np.issubdtype(states.dtype, np.number):
            self.problems.append(
                f"{label}: {path} must be a numeric (N, D) array, got {states.dtype} {states.shape}"
            )
            return None
        if n_images and len(states) != n_images:
            self.problems.append(
                f"{label}: {path} has {len(states)} states for {n_images} images per camera"
            )
        if not np.isfinite(states).all():
            bad = np.argwhere(~np.isfinite(states))[0]
            self.problems.append(f"{label}: {path} holds NaN or inf (first at row {bad[0]})")
        return states.astype(np.float32)


def _discover_cameras(root: Path, names: Sequence[str]) -> list[str]:
    cams: set[str] = set()
    for n in names:
        if (root / n).is_dir():
            cams.update(p.name for p in (root / n).iterdir() if p.is_dir())
    return sorted(cams)


def _as_tensordict(groups: list[tuple[dict, int, int]], cameras: Sequence[str]) -> TensorDict:
    keys = list(cameras) + ([STATE_KEY] if STATE_KEY in groups[0][0] else [])
    data = {k: torch.from_numpy(np.concatenate([g[k] for g, _, _ in groups])) for k in keys}
    n = [len(g[cameras[0]]) for g, _, _ in groups]
    data[MILESTONE_KEY] = torch.cat(
        [torch.full((k,), z, dtype=torch.long) for k, (_, z, _) in zip(n, groups, strict=True)]
    )
    data[NEXT_MILESTONE_KEY] = torch.cat(
        [torch.full((k,), y, dtype=torch.long) for k, (_, _, y) in zip(n, groups, strict=True)]
    )
    return TensorDict(data, batch_size=[sum(n)])


def load_milestone_set(root: str | os.PathLike) -> MilestoneSet:
    """Load and validate a milestone set folder.

    Args:
        root: the folder holding ``graph.yaml``.

    Returns:
        A :class:`MilestoneSet` whose ``examples`` are ready for the success classifiers
        and whose ``predictor_data()`` is ready for the task predictor.

    Raises:
        MilestoneSetError: listing every problem, each naming its file or milestone.

    Example:
        >>> ms = load_milestone_set("my_task")  # doctest: +SKIP
        >>> ms.examples["cam0"].shape, ms.graph.names  # doctest: +SKIP
        (torch.Size([900, 84, 84, 3]), ('reach', 'reposition', 'pickup'))
    """
    root = Path(root)
    if not root.is_dir():
        raise MilestoneSetError(root, [f"{root}: not a folder"])
    doc, problems = _parse_graph(root)
    if problems:
        raise MilestoneSetError(root, problems)
    graph_path = root / GRAPH_FILE
    milestones, problems = _milestones_from_doc(doc, graph_path)
    if problems:
        raise MilestoneSetError(root, problems)
    graph = MilestoneGraph(tuple(milestones))

    cameras = doc.get("cameras") or _discover_cameras(root, graph.names)
    if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
        raise MilestoneSetError(root, [f"{graph_path}: 'cameras' must be a list of folder names"])
    if not cameras:
        raise MilestoneSetError(
            root, [f"{root}: no camera folders found (expected e.g. {graph.names[0]}/cam0/)"]
        )

    reader = _GroupReader(problems)
    groups = []
    for z, m in enumerate(graph.milestones):
        data = reader.read(root / m.name, f"milestone '{m.name}'", cameras)
        groups.append((data, z, graph.index(m.next)))

    label_groups, label_dirs = [], []
    labels = doc.get("labels") or []
    if not isinstance(labels, list):
        problems.append(f"{graph_path}: 'labels' must be a list of {{dir, next}} entries")
        labels = []
    for i, entry in enumerate(labels):
        if not isinstance(entry, dict) or "dir" not in entry or "next" not in entry:
            problems.append(f"{graph_path}: labels[{i}] must be a mapping with 'dir' and 'next'")
            continue
        if entry["next"] not in graph.names:
            problems.append(
                f"{graph_path}: labels[{i}] ({entry['dir']}) has next '{entry['next']}', "
                "which is not a milestone"
            )
            continue
        data = reader.read(root / entry["dir"], f"labels '{entry['dir']}'", cameras)
        label_groups.append((data, -1, graph.index(entry["next"])))
        label_dirs.append(str(entry["dir"]))

    all_groups = groups + label_groups
    with_states = [g is not None and STATE_KEY in g for g, _, _ in all_groups]
    if any(with_states) and not all(with_states):
        missing = [
            m.name for m, has in zip(graph.milestones, with_states, strict=False) if not has
        ] + [d for d, has in zip(label_dirs, with_states[len(groups) :], strict=True) if not has]
        problems.append(
            f"{STATES_FILE} is present for some milestones but missing for: {', '.join(missing)}"
        )
    dims = {g[STATE_KEY].shape[1] for g, _, _ in all_groups if g and g.get(STATE_KEY) is not None}
    if len(dims) > 1:
        problems.append(f"{STATES_FILE} files have different state sizes: {sorted(dims)}")
    if problems:
        raise MilestoneSetError(root, problems)

    examples = _as_tensordict(groups, cameras)
    labelled = (
        _as_tensordict(label_groups, cameras)
        if label_groups
        else examples[:0].clone()  # an empty TensorDict with the same keys
    )
    return MilestoneSet(
        root=root,
        graph=graph,
        cameras=tuple(cameras),
        image_shape=reader.image_shape,
        state_dim=dims.pop() if dims else None,
        examples=examples,
        labelled=labelled,
    )


# ----------------------------------------------------------------------------- writing


def _to_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _write_group(folder: Path, data: Mapping, cameras: Sequence[str]) -> None:
    for cam in cameras:
        imgs = _to_numpy(data[cam])
        if imgs.dtype != np.uint8 or imgs.ndim != 4 or imgs.shape[-1] != 3:
            raise ValueError(
                f"{folder}: camera '{cam}' images must be uint8 (N, H, W, 3), "
                f"got {imgs.dtype} {imgs.shape}"
            )
        (folder / cam).mkdir(parents=True)
        for i, img in enumerate(imgs):
            ok = cv2.imwrite(str(folder / cam / f"{i:04d}.png"), img[..., ::-1])
            if not ok:
                raise OSError(f"could not write {folder / cam / f'{i:04d}.png'}")
    if STATE_KEY in data and data[STATE_KEY] is not None:
        np.save(folder / STATES_FILE, _to_numpy(data[STATE_KEY]).astype(np.float32))


def write_milestone_set(
    root: str | os.PathLike,
    graph: MilestoneGraph,
    examples: Mapping[str, Mapping[str, np.ndarray | torch.Tensor]],
    labelled: Sequence[tuple[str, Mapping[str, np.ndarray | torch.Tensor]]] = (),
    overwrite: bool = False,
) -> Path:
    """Write a milestone set in the folder format, atomically.

    The set is written to a temporary folder beside ``root`` and renamed into place, so
    an interrupted write never leaves a half-written set; the result is validated by
    :func:`load_milestone_set` before the rename.

    Args:
        root: destination folder (must not exist, or be empty, unless ``overwrite``).
        graph: the milestones and their edges.
        examples: per milestone name, ``{camera: uint8 (N, H, W, 3), "state": (N, D)}``.
        labelled: extra states for the task predictor, as ``(next_milestone, data)`` groups.
        overwrite: replace an existing set at ``root``.

    Returns:
        ``root`` as a :class:`~pathlib.Path`.

    Example:
        >>> import numpy as np, tempfile, os
        >>> g = MilestoneGraph((Milestone("a", "b"), Milestone("b", "a")))
        >>> img = np.zeros((2, 8, 8, 3), np.uint8)
        >>> d = os.path.join(tempfile.mkdtemp(), "set")
        >>> ms = load_milestone_set(write_milestone_set(d, g, {"a": {"cam0": img}, "b": {"cam0": img}}))
        >>> ms.examples["cam0"].shape
        torch.Size([4, 8, 8, 3])
    """
    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise FileExistsError(f"{root} exists and is not empty (pass overwrite=True to replace it)")
    missing = [n for n in graph.names if n not in examples]
    if missing:
        raise ValueError(f"no examples given for milestone(s) {missing}")
    cameras = sorted(k for k in next(iter(examples.values())) if k != STATE_KEY)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    try:
        doc = graph.to_yaml_dict()
        doc["cameras"] = cameras
        for name in graph.names:
            _write_group(tmp / name, examples[name], cameras)
        if labelled:
            doc["labels"] = []
            for i, (next_name, data) in enumerate(labelled):
                rel = f"labels/{i:03d}_{next_name}"
                _write_group(tmp / rel, data, cameras)
                doc["labels"].append({"dir": rel, "next": next_name})
        (tmp / GRAPH_FILE).write_text(yaml.safe_dump(doc, sort_keys=False))
        load_milestone_set(tmp)
        if root.exists():
            shutil.rmtree(root)
        os.replace(tmp, root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root
