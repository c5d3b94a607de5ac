"""The simulator side of dtpipe: robosuite env workers that dtpipe drives over stdin/stdout.

Rust owns every loop; this package only builds and steps robosuite envs.
"""
