"""Research tools beside the main job: training, evaluation, benchmarks, the simulator report."""
