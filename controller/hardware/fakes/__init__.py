"""Hardware test doubles that speak the real wire protocols (no hardware needed).

* ``FakeServoBus``: Feetech STS3215 servos behind a pseudo-terminal pair (the driver opens the pty's
  slave path with pyserial exactly as it opens ``/dev/ttyACM0``);
* ``FakePiperFirmware``: a thread on python-can's ``virtual`` bus that decodes the frames
  ``piper_sdk`` sends and answers with the arm's feedback frames;
* ``VideoFileCapture`` / ``StallingCapture``: ``cv2.VideoCapture`` stand-ins for the camera driver.

Used by the tests and by ``doctor --selftest``-style checks; never by the station itself.
"""
