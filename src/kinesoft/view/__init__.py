"""kinesoft.view: the live browser view of the hand (viser) and teaching with workspace feedback.

    from kinesoft.view.live import LiveView, ViewStatus       # needs the optional 'view' extra (viser)
    from kinesoft.view.run import ViewConfig, run_view         # kinesoft view
    from kinesoft.view.teach import TeachConfig, run_teach     # kinesoft teach

Importing this package imports neither viser nor the simulator.
"""
