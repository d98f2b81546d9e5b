"""The state line: how Markov the policy's state is (one-step prediction, 41 / 48 / 56 values)."""
