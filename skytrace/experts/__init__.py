"""Detection experts: each turns a stream of frames into per-frame boxes (paper III-B).

Built-ins are registered by name in :mod:`skytrace.registry`; plugins come from the
``skytrace.experts`` entry-point group.
"""

#: K = 3 offline experts, as the paper's K = 3 (Sec. IV-A); see each module.
DEFAULT_EXPERTS: tuple[str, ...] = ("motion", "sky-contrast", "tracker")
