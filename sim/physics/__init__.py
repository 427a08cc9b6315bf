"""Error models of the simulated machine, one module each, every one seeded, configurable and
off in the ``ideal`` profile:

- :mod:`sim.physics.settling`: servo lag and a damped structural oscillation excited by every
  change of acceleration (so it rings after each move, harder after a harder deceleration);
- :mod:`sim.physics.backlash`: lost motion between the motor (encoder) and the load;
- :mod:`sim.physics.thermal`: a warm-up curve plus slow ambient swings, and what they move
  (camera-to-nozzle offset, axis scales, the up-looking camera);
- :mod:`sim.physics.slip`: the die shifting, turning and tilting on the nozzle at pick, and
  slipping at place;
- :mod:`sim.physics.tape`: wafer tape stretch (a locally non-uniform die grid);
- :mod:`sim.physics.optics`: defocus blur and illumination fall-off.

Each model's ``to_dict()`` is its entry in the truth file's ``imperfections``.
"""
