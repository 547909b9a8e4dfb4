"""HPSO Mocap add-on: import point-cloud sequences, add the 24-dof rig, fit and key.

In Blender: File > Import > Point Cloud Sequence (one object whose points follow the
timeline), then in the 3D viewport's sidebar tab "Mocap": Add HPSO Armature, Fit Sequence
(the engine runs as a separate process; keys stream in; Esc or Cancel keeps what is keyed),
Fit Current Frame, exports.  From scripts (``blender --background --python ...``) call
the workers directly: ``cloud_import.load``, ``armature.build_armature``, ``fit.run_fit``,
``keying.key_record``.

Layers: ``rig``, ``client``, ``cloud_io``, ``engine_link`` need no bpy (tested in plain
Python); ``armature``, ``keying``, ``cloud_import``, ``fit`` hold the bpy work; ``ops_*``,
``panel``, ``properties``, ``preferences`` are the thin UI over them.

This file imports nothing from Blender at module level, so the bpy-free modules
(``client``, ``cloud_io``, ``rig``, ``engine_link``) import in plain Python for tests; the
Blender classes are imported and registered in ``register()``.
"""

from __future__ import annotations


def _classes() -> tuple:
    from .ui import armature_ops as ops_armature
    from .ui import calibrate_ops as calibrate_op
    from .ui import cloud_ops as ops_cloud
    from .ui import (
        export_ops,
        panel,
        preferences,
        properties,
    )
    from .ui import fit_ops as ops_fit

    return (
        preferences.HPSO_AddonPreferences,
        properties.HPSO_PG_settings,
        ops_cloud.HPSO_OT_import_cloud,
        ops_armature.HPSO_OT_add_armature,
        calibrate_op.HPSO_OT_calibrate_subject,
        ops_fit.HPSO_OT_fit_sequence,
        ops_fit.HPSO_OT_fit_current_frame,
        ops_fit.HPSO_OT_cancel_fit,
        ops_fit.HPSO_OT_resume_fit,
        ops_fit.HPSO_OT_key_jsonl,
        ops_fit.HPSO_OT_check_engine,
        # -- export / retarget classes (helper H6's modules) go here ----------------------
        *export_ops.CLASSES,
        panel.HPSO_PT_main,
        panel.HPSO_PT_subject,
        panel.HPSO_PT_fit,
        panel.HPSO_PT_export,
    )


classes: tuple = ()


def register() -> None:
    import bpy

    from .blender import cloud as cloud_import
    from .ui import armature_ops as ops_armature
    from .ui import cloud_ops as ops_cloud

    global classes
    classes = _classes()
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.hpso = bpy.props.PointerProperty(type=classes[1])
    bpy.types.TOPBAR_MT_file_import.append(ops_cloud.menu_import)
    bpy.types.VIEW3D_MT_armature_add.append(ops_armature.menu_add)
    cloud_import.register_handlers()


def unregister() -> None:
    import bpy

    from .blender import cloud as cloud_import
    from .ui import armature_ops as ops_armature
    from .ui import calibrate_ops as calibrate_op
    from .ui import cloud_ops as ops_cloud
    from .ui import fit_ops as ops_fit

    session = ops_fit.ACTIVE.get("session")
    if session is not None:
        session.cancel()  # never leave an engine running behind a disabled add-on
    calibrate_op.stop_active()
    cloud_import.unregister_handlers()
    bpy.types.VIEW3D_MT_armature_add.remove(ops_armature.menu_add)
    bpy.types.TOPBAR_MT_file_import.remove(ops_cloud.menu_import)
    del bpy.types.Scene.hpso
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
