"""The lean robot process: onnxruntime + Zenoh. Never imports torch, open_clip, sklearn
or pybullet (a test proves it in a subprocess)."""
