"""A trained policy's network as C99 (``c_code``) or ONNX (``onnx_model``), and the parity checks
against the Python network (``parity``)."""
