"""Entry points that train, evaluate and serve policies, each `python -m benchmarks.run.NAME`: train,
train_backbone, base_asset, evaluate, experiment, ablate, demo, serve and serve_client.
"""
