"""The ABB driver: an IRC5 running the open RAPID server (ROS-Industrial abb_driver), over
the simple_message protocol on TCP (:mod:`drivers.abb.simple_message`,
:mod:`drivers.abb.client`, :mod:`drivers.abb.driver`), and its controller emulator
(:mod:`drivers.abb.emulator`). ``drivers.abb.config`` is the ``robot:`` section's model.
"""
