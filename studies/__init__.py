"""teleonudge.studies — experiments, simulated participants, metrics, reports and the
``teleonudge`` command line (thesis 5, 6)."""
