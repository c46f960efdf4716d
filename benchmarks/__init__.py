"""adele's benchmarks and diagnostics: scripts (``python benchmarks/bench_raster.py --help``) and, for the tests,
a package (``from benchmarks import run_timeline``; pytest puts the repository root on sys.path)."""
