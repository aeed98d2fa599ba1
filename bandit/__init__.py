"""teleonudge.bandit — the contextual-bandit recommender of thesis 4.3.3–4.3.5."""
