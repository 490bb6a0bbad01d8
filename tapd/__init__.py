"""TaPD: Observation-Adaptive Forecaster + Temporal Backfilling Module."""
