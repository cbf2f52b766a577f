"""The proxy agent (paper section III.C): PPO motion imitation with privileged state."""
