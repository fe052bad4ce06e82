"""The pruning-coefficient search (COM-PACT, Sec. "Pruning Coefficient Search"): where pruning meets the agent."""
