"""Encoders and decoders that the thin model files (``demo``, ``hivt``) and TaPD's TBM compose."""
