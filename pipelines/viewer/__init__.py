"""`pointweave view`: a browser viewer (viser) that renders live, edits camera paths and shows support.

Modules (the non-UI logic is testable without a browser):

    live         one camera → one image: the views that serve it (per-frame context), a shared
                 encode cache, cancellable between render chunks
    progressive  the render loop: a low-resolution frame at once while the camera moves, refined
                 in steps once it stops, cancelled as soon as it moves again
    path_editor  the camera-path model (keyframes, duration, FPS, FOV, loop) and nerfstudio
                 ``camera_path.json`` I/O (both viewers' formats)
    overlay      the support overlay (the fly-through's measure: capture spacings, degrees)
    render_state what each tab renders now: its camera (viser <-> OpenCV w2c), its progressive loop,
                 its latest renders and the readout
    control_panel
                 the page's controls, section by section, and their callbacks
    app          the viser server: lifecycle, the 3D scene (frusta, points, splats, path), the path
                 file I/O and the Render job, and the wiring between the parts
"""
