from stack_helpers import procs  # noqa: F401  (fixture)
