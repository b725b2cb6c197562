"""Real autopilots in the SITL loop (today: ArduPilot's own ArduCopter SITL binary).

``sitl/real_autopilot/ardupilot.py`` starts ``arducopter`` in a temp dir, flies it from a
pymavlink ground station that is also the *truth bridge* (simulator truth -> camera
renderer poses + a JSONL truth log), and runs ``homeward run`` against it. See
``sitl/README-camera.md``, "Real autopilots: the truth bridge".
"""
