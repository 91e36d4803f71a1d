"""The cycle's pure computation on loaded inputs: the agent's calls, the decision, the
plan's reason. No database I/O here."""
