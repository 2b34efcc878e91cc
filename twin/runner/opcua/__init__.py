"""The twin on the table's network over OPC UA (asyncua): ``twin shadow --opcua`` (subscribe to a controller and
shadow the table live), ``twin serve --opcua`` (the twin as a server: set points, predictions, the model) and
``twin rehearse --opcua`` (a stand-in table on the FMUs, paced at real time). Knows asyncua and the record's
columns; the shadow itself is ``runner.field``'s engine (``LiveTracker``, ``run_shadow``). May import
``runner.field`` and the packages below it (tests/test_layout.py).
"""
