"""Real and recorded cameras behind the ``Camera`` interface (issue #15).

``opencv`` (:mod:`drivers.camera.opencv`): a USB camera, a video file or a network stream
through ``cv2.VideoCapture``. ``replay`` (:mod:`drivers.camera.replay`): a recording made
by ``cell record`` (:mod:`drivers.camera.recording`) played back. Importing this package
imports neither OpenCV nor a device: each module is imported when its camera is built.
"""
