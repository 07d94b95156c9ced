"""`ibr view`: a 3D viewer of a workdir (viser) with a camera-path editor: server.py builds
the scene and the GUI, editor.py edits, previews, saves and renders keyframes, and
keyframes.py is the keyframe file the path stage reads."""
