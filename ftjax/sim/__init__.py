"""Synthetic forest, simulated spinning lidar and robot drive: the embedded default data of ftjax.

    world = make_world(seed=0, density=1.0, size=(40, 40))
    path = plan_path(world, seed=0, duration=20)
    rec = simulate(world, path, duration=20)            # -> Recording (scans, poses, collision states)
    write_recording_bag(rec, "runs/forest.bag", "ros1")  # or simulate_bag(...) for all of it
    rays = recording_rays(rec)                           # world-frame RayBatch without a bag
    world.classify(points), world.traversable(points)    # ground truth
"""
from ftjax.sim.lidar import VLP16, cast_rays
from ftjax.sim.recording import (Mount, Recording, recording_rays, simulate, simulate_bag,
                                 write_recording_bag)
from ftjax.sim.robot import Drive, Path, Robot, drive, plan_path
from ftjax.sim.world import (CLASS_IDS, CLASS_NAMES, MATERIAL_NAMES, TRAVERSABLE, SceneSpec, World, class_table,
                             custom_world, make_world)

__all__ = ["VLP16", "cast_rays", "Mount", "Recording", "recording_rays", "simulate", "simulate_bag",
           "write_recording_bag", "Drive", "Path", "Robot", "drive", "plan_path", "CLASS_IDS", "CLASS_NAMES",
           "MATERIAL_NAMES", "TRAVERSABLE", "SceneSpec", "World", "class_table", "custom_world", "make_world"]
