def test_open3d_imports_in_the_created_environment():
    """Open3D's wheel needs libusb-1.0; pipeline.io.o3d preloads the libusb-package copy."""
    from pipeline.io.o3d import import_open3d

    o3d = import_open3d()
    mesh = o3d.geometry.TriangleMesh.create_box()
    assert len(mesh.triangles) == 12
