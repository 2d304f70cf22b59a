"""Models of the plant: the Tustin-Net, its fast adapted form, the baselines (LSTM, ESN, next-state MLP),
and their files on disk (safetensors + config.json)."""
