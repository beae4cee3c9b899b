"""The rules beyond the paper's relearning loop, one module each: its settings (a
:class:`~navlearn.settings.Section`, a table of the run file that is on where it is
there) and its :class:`~navlearn.adapt.extension.Extension`.

May import :mod:`navlearn.adapt.loop` (for types), :mod:`navlearn.adapt.monitor`, the
learner, the recorder and the simulator; not :mod:`navlearn.adapt.relearn` or the
sequence, which import these.
"""
