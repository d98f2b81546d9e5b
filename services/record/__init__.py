"""Recording, replay and inspection of the bus: MCAP files, and Foxglove's view of them.

- :mod:`.log`: the MCAP writer and reader (crash-safe chunks, a reader for cut files);
- :mod:`.views`: bus messages as Foxglove well-known messages (pose, points, path, mode);
- :mod:`.recorder`: ``swervenav record`` (and ``swervenav up --record DIR``);
- :mod:`.replay`: ``swervenav replay`` (a view, never a driver);
- :mod:`.inspect`: ``swervenav inspect`` (summary and trajectory plot);
- :mod:`.bridge`: ``swervenav foxglove`` (the live Foxglove WebSocket view).
"""
