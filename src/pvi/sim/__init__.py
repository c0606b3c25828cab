"""The built-in simulator (the embedded default data): SYNTHETIC street scenes written in the real
on-disk formats of Euro-PVI and nuScenes v1.0.

Modules, in data-flow order:

* ``config``    typed, checked view of ``simulate.<dataset>`` in params.yaml (every knob lives there);
* ``world``     the street of a sequence (carriageway, kerbs, sidewalks, buildings, side street,
                crosswalks, parked cars, furniture, annotated barriers/cones) and its world JSON;
* ``scenario``  pedestrians / bicyclists with intents and routes, the ego and other vehicles;
* ``engine``    the loop: Helbing-Molnar social force for agents, IDM + time-to-collision yielding
                for vehicles, each reacting to the others;
* ``annotate``  world frame, annotation range, noise and occlusion gaps -> ``SeqLog``;
* ``europvi``   writer of train.json / valtest.json, ego pose files (and the valtest id rule);
* ``nuscenes``  writer of the 13 v1.0 tables and the map masks;
* ``rig``, ``scene``, ``camera``, ``lidar``, ``sensors``: the simulated sensors -- calibrations,
                what they see, a flat-shaded pinhole camera (OpenCV), a ray-cast spinning lidar,
                and the per-sequence camera / lidar files of both formats;
* ``generate``  planning (ids, seeds, timestamps), running (process pool) and writing a dataset,
                and ``simulate_tables`` (the same sequences in memory as the normalised tables).

The profiles ``europvi`` (narrow streets, close encounters, strong reactions, scene selection
around interactions) and ``nuscenes`` (wide multi-lane roads, plazas, traffic, red lights, weak
reactions) differ in their params only.  What is approximated is said in each module; in short:
the street is one segment (plus at most one side street), vehicles keep their lanes, annotation
attributes (visibility, lidar/radar point counts) depend on distance only (not on the simulated
lidar), and the camera images are synthetic flat-shaded renderings (``pvi.sim.camera``).
"""
from pvi.sim.generate import simulate_dataset, simulate_tables

__all__ = ["simulate_dataset", "simulate_tables"]
