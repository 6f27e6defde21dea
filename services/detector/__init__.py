"""The detector server: ``POST /v1/detect`` over a ``goalvlm.perception.Detector`` backend."""
