"""The reasoner server: ``POST /v1/reason`` over a ``goalvlm.perception.Reasoner`` backend."""
