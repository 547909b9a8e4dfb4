"""Test helpers shared by the suite and the benchmarks: numpy references of the kernels
(``naive``, ``naive_bvh``), synthetic motions and clouds (``synthetic``, ``addon_scenes``)
and writers of good and bad input files (``bad_inputs``).  Not collected by pytest."""
