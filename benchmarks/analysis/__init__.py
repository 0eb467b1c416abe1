"""What a trained policy or its runs show: the experiment report, diagnostics and probes (bank_readout,
localization_probe, grasp_probe, openloop, augment_shift), episode-by-episode comparison and rerun
recordings, each `python -m benchmarks.analysis.NAME` where it has a CLI.
"""
