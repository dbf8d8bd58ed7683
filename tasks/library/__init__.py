"""The built-in jobs, written on the primitives; each module exposes ``SPEC: TaskSpec``.

:mod:`tasks.registry` imports every module here and lists its ``SPEC`` in ``TASKS``.
"""
