"""Benchmarks and evaluation of every stage (`cha bench NAME`), apart from the runtime code in
cha_core and cha_ros. One module or sub-package per stage; shared table printer, plot helper
and result cache in `cha_bench.common`.

Only benchmarks read data from outside the repo: the optional evaluation data in
cha_bench.common.SHARED_DATA (../shared/data beside the repository), and each says so when it is
absent."""
