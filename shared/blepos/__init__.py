"""blepos: BLE indoor positioning with a Gaussian-process LOS/NLOS classifier.

Implements Ghaffari Jadidi, Patel and Valls Miro, "Gaussian Processes Online
Observation Classification for RSSI-based Low-cost Indoor Positioning
Systems", ICRA 2018. One subpackage a layer, each importing only those below
it (docs/architecture.md): ``tools`` (the ``blepos`` command) > ``runtime``
(Zenoh runtime, settings, the services' handlers) > ``wire`` (messages, codec,
keys, recordings, site files) | ``engine`` (filter specs, tracker, calibration
fits, model files) > ``core`` (path loss, GP classifier, decision surface,
particle filter, CRLB, metrics: pure, no I/O, no clock, randomness only
through an explicit ``numpy.random.Generator``).
"""

__version__ = "0.1.0"
