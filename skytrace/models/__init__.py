"""skytrace.models"""

from __future__ import annotations

import threading

#: Held while a learned model is built from pretrained weights. transformers builds a model
#: on torch's meta device and fills it in, with torch's tensor constructors patched for
#: the whole process meanwhile: a second thread building another model then got meta
#: tensors too ("Cannot copy out of meta tensor"), as when a segmented expert that reads
#: ahead loads SAM in its own thread while the labeller loads YOLO in the main one.
PRETRAINED_LOCK = threading.RLock()
