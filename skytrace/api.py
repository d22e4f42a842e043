"""The Python API: ``skytrace label``, ``acquire`` and ``run`` as functions, and the dataset reader.

Importing this module is cheap; each call imports the stages it runs. Results are the
plain types of :mod:`skytrace.types`: ``label`` returns a :class:`~skytrace.types.LabelResult`
(``.to_arrow()``, ``.to_pandas()``, ``.write(dir)``).

>>> import skytrace
>>> result = skytrace.label("clip.mp4", drone_class="dji-mavic-3", intrinsics=(1400, 1400, 960, 540))
>>> result.to_pandas()[["time_s", "X", "Y", "Z"]]  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

import numpy as np

from skytrace.types import Intrinsics, LabelResult, SkytraceError

if TYPE_CHECKING:
    from skytrace.io.tables import Dataset
    from skytrace.run.acquire import AcquireConfig, AcquireReport
    from skytrace.run.corpus import RunConfig, RunProgress, RunReport
    from skytrace.run.label import LabelConfig

PathLike = str | os.PathLike[str]
#: Intrinsics as the API takes them: an ``Intrinsics``, ``(fx, fy, cx, cy)`` in pixels of the
#: video, the CLI's ``"fx,fy,cx,cy"`` text, or the path of a JSON file.
IntrinsicsLike = Intrinsics | Sequence[float] | PathLike | None


def label(
    path: PathLike,
    *,
    drone_class: str | None = None,
    intrinsics: IntrinsicsLike = None,
    camera_pitch_deg: float | None = None,
    experts: Sequence[str] | None = None,
    classifier: str | None = None,
    refine: str | None = None,
    observation: str | None = None,
    hfov_deg: float | None = None,
    config: LabelConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LabelResult:
    """Label one video: its 2D box and 3D trajectory (camera frame, metres) per frame.

    ``drone_class`` is a catalog slug (``skytrace drones``) and overrides the classifier's
    type; ``camera_pitch_deg`` is the camera's tilt above the horizon (default 0);
    ``classifier`` is ``patch`` (default), ``clip``, ``vlm`` or ``none``; ``refine`` is
    ``rts`` (default), ``ekf`` or ``none``; ``observation`` is ``box`` (default), ``paper`` or
    ``width``. A keyword left at ``None`` keeps the value of ``config`` (default
    :class:`~skytrace.run.label.LabelConfig`). Nothing is written: call ``.write(dir)``.
    """
    from skytrace.run.label import label_video

    cfg = label_config(
        drone_class=drone_class,
        intrinsics=intrinsics,
        camera_pitch_deg=camera_pitch_deg,
        experts=experts,
        classifier=classifier,
        refine=refine,
        observation=observation,
        hfov_deg=hfov_deg,
        config=config,
    )
    return label_video(Path(path), cfg, progress=progress)


def label_frames(
    frames: Iterable[np.ndarray],
    *,
    fps: float,
    drone_class: str | None = None,
    intrinsics: IntrinsicsLike = None,
    camera_pitch_deg: float | None = None,
    experts: Sequence[str] | None = None,
    classifier: str | None = None,
    refine: str | None = None,
    observation: str | None = None,
    hfov_deg: float | None = None,
    config: LabelConfig | None = None,
    frame_count: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LabelResult:
    """:func:`label` for frames already decoded: (H, W) grey or (H, W, 3) RGB uint8 arrays.

    Frames are used one at a time; pass a generator to keep memory flat.
    """
    from skytrace.run.label import label_frames as run_frames

    cfg = label_config(
        drone_class=drone_class,
        intrinsics=intrinsics,
        camera_pitch_deg=camera_pitch_deg,
        experts=experts,
        classifier=classifier,
        refine=refine,
        observation=observation,
        hfov_deg=hfov_deg,
        config=config,
    )
    return run_frames(frames, fps, cfg, frame_count=frame_count, progress=progress)


def label_config(
    *,
    drone_class: str | None = None,
    intrinsics: IntrinsicsLike = None,
    camera_pitch_deg: float | None = None,
    experts: Sequence[str] | None = None,
    classifier: str | None = None,
    refine: str | None = None,
    observation: str | None = None,
    hfov_deg: float | None = None,
    config: LabelConfig | None = None,
) -> LabelConfig:
    """The :class:`~skytrace.run.label.LabelConfig` the keywords of :func:`label` describe."""
    from skytrace.labelling.drones import get as drone_type
    from skytrace.refine.config import ObservationName, RefineName
    from skytrace.run.label import LabelConfig

    for name, value, allowed in (
        ("refine", refine, get_args(RefineName)),
        ("observation", observation, get_args(ObservationName)),
    ):
        if value is not None and value not in allowed:
            raise SkytraceError(f"{name} must be {' | '.join(allowed)}, got {value!r}")
    if drone_class is not None:
        drone_type(drone_class)
    base = config or LabelConfig()
    given, file = intrinsics_argument(intrinsics)
    refine_changes: dict[str, Any] = {
        k: v
        for k, v in (
            ("method", refine),
            ("observation", observation),
            ("camera_pitch_deg", None if camera_pitch_deg is None else float(camera_pitch_deg)),
        )
        if v is not None
    }
    changes: dict[str, Any] = {"refine": dataclasses.replace(base.refine, **refine_changes)}
    if classifier is not None:
        changes["classify"] = dataclasses.replace(
            base.classify, classifier=None if classifier == "none" else classifier
        )
    if drone_class is not None:
        changes["drone_class"] = drone_class
    if given is not None or file is not None:
        changes.update(intrinsics=given, intrinsics_file=file)
    if experts is not None:
        changes["experts"] = tuple(experts)
    if hfov_deg is not None:
        changes["hfov_deg"] = float(hfov_deg)
    return dataclasses.replace(base, **changes)


def intrinsics_argument(
    value: IntrinsicsLike,
) -> tuple[Intrinsics | tuple[float, float, float, float] | None, str | None]:
    """``(given, file)`` for :class:`LabelConfig` from any :data:`IntrinsicsLike`.

    A string names a file when such a file exists (whatever its suffix) or ends in
    ``.json``; otherwise it is read as ``fx,fy,cx,cy``.
    """
    from skytrace.geometry.camera import parse_pinhole

    if value is None or isinstance(value, Intrinsics):
        return value, None
    if isinstance(value, str | os.PathLike):
        text = os.fspath(value)
        if isinstance(value, os.PathLike) or text.endswith(".json") or Path(text).is_file():
            return None, text
        return parse_pinhole(text), None
    try:
        fx, fy, cx, cy = (float(v) for v in value)
    except (TypeError, ValueError):
        raise SkytraceError(
            f"intrinsics must be (fx, fy, cx, cy) in pixels, got {value!r}"
        ) from None
    return (fx, fy, cx, cy), None


def acquire(
    out: PathLike,
    *,
    folders: Sequence[PathLike] = (),
    urls: Sequence[PathLike] = (),
    topic: str | None = None,
    platform: str | None = None,
    label: bool = False,
    drone_class: str | None = None,
    camera_pitch_deg: float | None = None,
    config: AcquireConfig | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> AcquireReport:
    """Build or resume a dataset in ``out``: find videos (folders, URL-list files, or a
    platform search for ``topic``), keep their static-view segments with a visible drone
    as clips, and with ``label`` label each clip. Re-running continues where it stopped."""
    from skytrace.acquisition.sources import FolderSource, Source, UrlListSource
    from skytrace.run.acquire import AcquireConfig
    from skytrace.run.acquire import acquire as run_acquire

    if not (folders or urls or topic):
        raise SkytraceError("say where videos come from: folders=, urls= or topic= with platform=")
    cfg = config or AcquireConfig()
    if label:
        label_cfg = label_config(
            drone_class=drone_class,
            camera_pitch_deg=camera_pitch_deg,
            config=cfg.label_config,
        )
        cfg = dataclasses.replace(cfg, label=True, label_config=label_cfg)
    sources: list[Source] = [FolderSource(Path(f)) for f in folders]
    sources += [UrlListSource(Path(u), cfg.policy) for u in urls]
    return run_acquire(Path(out), sources, cfg, topic=topic, platform=platform, progress=progress)


def label_dataset(
    dataset: PathLike,
    *,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    drone_class: str | None = None,
    camera_pitch_deg: float | None = None,
    classifier: str | None = None,
    config: RunConfig | None = None,
    progress: Callable[[RunProgress], None] | None = None,
) -> RunReport:
    """Label every clip of ``dataset`` (made by :func:`acquire`) not labelled yet, with
    ``executor`` ``local``, ``process`` (``workers`` processes) or ``ray`` (``address``: an
    existing cluster). Writes the ``clips`` and ``frames`` tables, the card and the
    manifest; read them with :func:`open_dataset`. Safe to run again, or twice at once."""
    from skytrace.run.corpus import RunConfig, run_corpus

    base = config or RunConfig()
    label_cfg = label_config(
        drone_class=drone_class,
        camera_pitch_deg=camera_pitch_deg,
        classifier=classifier,
        config=base.label,
    )
    cfg = dataclasses.replace(
        base,
        executor=executor,
        workers=workers if workers is not None else base.workers,
        address=address or base.address,
        label=label_cfg,
    )
    return run_corpus(Path(dataset), cfg, progress=progress)


def open_dataset(path: PathLike, *, as_pandas: bool = False, verify: bool = False) -> Dataset:
    """The ``clips`` and ``frames`` tables of a labelled dataset (pyarrow tables, or pandas
    with ``as_pandas``); ``verify`` checks every file against the manifest's sha256 first.

    The same tables with Hugging Face ``datasets``, one table a call (their columns differ)::

        frames = datasets.load_dataset("parquet", data_files="DS/tables/frames/*.parquet", split="train")
    """
    from skytrace.io.tables import open_dataset as read

    return read(path, as_pandas=as_pandas, verify=verify)
