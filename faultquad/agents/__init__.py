"""Learning agents. ``pearl``: context-encoder SAC (PEARL), also plain SAC at latent size 0."""
