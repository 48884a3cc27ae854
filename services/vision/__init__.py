"""The vision service: stereo object identification (Sec. 3.2.2), visual servoing (Eq. 15-17), 2D template
matching for screws/holes, marker-free tool tracking for winding demonstrations (Sec. 4.2.1) and the
danger-zone safety monitor (Sec. 4.1.1).

Algorithms are plain modules usable without the bus; ``main.py`` wires them to it.
"""
