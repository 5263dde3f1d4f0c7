"""valve_model."""
