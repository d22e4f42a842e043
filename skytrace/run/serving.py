"""One learned crop classifier serving many labelling workers (Ray actors).

On a cluster the decoders, offline experts, fusion and refinement of each clip run in a
CPU task, while a learned classifier wants a GPU and large batches. :class:`ModelServer`
holds the classifier once (an actor, ``num_gpus`` as asked) and answers ``predict`` calls
from every task; calls that arrive together, from different clips, are stacked into one
batch of up to ``max_batch`` crops (waiting at most ``wait_ms`` for company).
:class:`ServedClassifier` is what a task holds instead of the model: the
:class:`~skytrace.labelling.classify.CropClassifier` protocol, cutting crops locally
(only the crop size and context cross the wire, never a frame) and sending them to the
server.
"""

from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from skytrace.types import SkytraceError


class ModelServer:
    """Holds one classifier; ``predict`` is safe to call from many threads at once."""

    def __init__(
        self,
        name: str,
        options: tuple[tuple[str, Any], ...] = (),
        max_batch: int = 256,
        wait_ms: float = 5.0,
    ) -> None:
        from skytrace.labelling.classify import make_classifier

        self.classifier = make_classifier(name, **dict(options))
        self.max_batch = max_batch
        self.wait_s = wait_ms / 1000.0
        self._requests: queue.Queue[tuple[np.ndarray, Future[Any]]] = queue.Queue()
        self.batches: list[tuple[int, int]] = []  # (calls, crops) per model call
        threading.Thread(target=self._serve, name="skytrace-model", daemon=True).start()

    def describe(self) -> dict[str, Any]:
        from skytrace.labelling.classify import frame_lags

        spec = getattr(self.classifier, "crop_spec", None)
        if spec is None:
            raise SkytraceError(
                f"classifier {self.classifier.name!r} has no crop_spec (crop size, context), "
                "so tasks cannot cut its crops; run it inside each task instead"
            )
        return {
            "name": self.classifier.name,
            "drone_types": tuple(self.classifier.drone_types),
            "crop_spec": tuple(spec),
            "frame_lags_s": frame_lags(self.classifier),
        }

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        done: Future[Any] = Future()
        self._requests.put((np.asarray(crops), done))
        result: tuple[np.ndarray, np.ndarray] = done.result()
        return result

    def batch_sizes(self) -> list[tuple[int, int]]:
        """(predict calls, crops) of every model call so far."""
        return list(self.batches)

    def _serve(self) -> None:
        while True:
            first = self._requests.get()
            pending = [first]
            size = len(first[0])
            while size < self.max_batch:
                try:
                    more = self._requests.get(timeout=self.wait_s)
                except queue.Empty:
                    break
                pending.append(more)
                size += len(more[0])
            try:
                cat_p, type_p = self.classifier.predict(np.concatenate([c for c, _ in pending]))
            except Exception as exc:  # every waiting caller gets the error
                for _, fut in pending:
                    fut.set_exception(exc)
                continue
            self.batches.append((len(pending), size))
            at = 0
            for crops, fut in pending:
                fut.set_result((cat_p[at : at + len(crops)], type_p[at : at + len(crops)]))
                at += len(crops)


@dataclass
class ServedClassifier:
    """A task's handle on a :class:`ModelServer` actor; a ``CropClassifier`` itself."""

    server: Any  # a Ray actor handle
    name: str
    drone_types: tuple[str, ...]
    crop_spec: tuple[int, float]
    frame_lags_s: tuple[float, ...] = (0.0,)

    @classmethod
    def connect(cls, server: Any) -> ServedClassifier:
        import ray

        info = ray.get(server.describe.remote())
        return cls(
            server, info["name"], info["drone_types"], info["crop_spec"], info["frame_lags_s"]
        )

    def crop(
        self, gray: Any, xyxy_px: np.ndarray, shifts_px: np.ndarray | None = None
    ) -> np.ndarray:
        """The served classifier's crop, cut here: one frame, or one per lag (a stack,
        ``shifts_px`` as :func:`~skytrace.models.patch.crop_stack` takes them)."""
        from skytrace.models.patch import as_stack, crop_patch, crop_stack

        size, context = int(self.crop_spec[0]), float(self.crop_spec[1])
        if self.frame_lags_s == (0.0,) and isinstance(gray, np.ndarray):
            return crop_patch(gray, xyxy_px, size, context)
        stack = as_stack(gray, len(self.frame_lags_s))
        return crop_stack(stack, xyxy_px, size, context, shifts_px=shifts_px)

    def predict(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import ray

        result: tuple[np.ndarray, np.ndarray] = ray.get(self.server.predict.remote(crops))
        return result

    def batches(self) -> list[tuple[int, int]]:
        import ray

        sizes: list[tuple[int, int]] = ray.get(self.server.batch_sizes.remote())
        return sizes

    def stop(self) -> None:
        import ray

        ray.kill(self.server)


def start_server(
    name: str,
    options: tuple[tuple[str, Any], ...],
    *,
    num_gpus: float,
    max_concurrency: int = 64,
) -> ServedClassifier:
    """Start a :class:`ModelServer` actor in the running Ray instance and connect to it."""
    import inspect

    import ray

    from skytrace import registry

    takes_device = "device" in inspect.signature(registry.resolve("classifiers", name)).parameters
    if num_gpus > 0 and takes_device:
        options = tuple((k, v) for k, v in options if k != "device") + (("device", "cuda"),)
    # No CPU of its own: it waits on its callers and the GPU; the tasks keep every core.
    actor = ray.remote(ModelServer).options(
        num_cpus=0, num_gpus=num_gpus, max_concurrency=max_concurrency
    )
    return ServedClassifier.connect(actor.remote(name, options))
