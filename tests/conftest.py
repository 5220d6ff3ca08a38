import os

os.environ.setdefault("MPLBACKEND", "Agg")
# Generated solvers compile at -Og here, about twice as fast as at the default -O2 (the compiles
# are most of a cold test run); the tests check answers, which do not depend on the level
# (test_codegen_cache's test_the_optimisation_level_names_the_library_not_the_answers).
os.environ.setdefault("OCBF_GYM_OPT", "-Og")
