"""The drone gateway service: ``goalvlm serve gateway`` or ``python -m services.gateway``."""
