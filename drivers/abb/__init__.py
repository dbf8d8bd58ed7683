"""The ABB IRC5 drivers: simple_message over TCP, EGM over UDP, and their emulators.

Importing the package imports nothing: each module is loaded where it is used, so that a
config loads its models (``drivers.abb.egm_config``) without a socket or protobuf.
"""
