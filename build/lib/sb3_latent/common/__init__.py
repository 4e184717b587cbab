"""What ReLA, LoLA and the TD3 baselines share."""
