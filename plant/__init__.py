"""teleonudge.plant — the common plant: MuJoCo simulation and the hardware bridge behind one
interface, controllers, state machines, nudge manager, logs (thesis 3.1–3.5, 4.4)."""
