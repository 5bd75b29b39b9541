"""The lab: simulator, study, benchmarks, pictures, evaluation, harness, fuzzing."""
