"""The networks and policies, and their ONNX export."""
