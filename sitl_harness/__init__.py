"""The SITL harness: fly whole swarms without hardware, and measure them.

Packages by job, each importing only those below it (``tests/unit/test_layers.py``
enforces the table; docs/architecture.md draws it):

==============  ==========================================================  =====================
package         what it is                                                  may import (harness)
==============  ==========================================================  =====================
``progress``,   progress bars, allocator tuning, run records (versions,     —
``allocator``,  JSON result files)
``records``
``metrics``     the paper's Table 2 metrics over any trajectory             —
``radio``       the swarm network emulator (range, loss, latency, jitter)   —
``batch``       the in-process batch engine: engine, observation, mission   metrics, records,
                events, results, trajectory plots, ``fcs-sitl batch``       progress
``emulator``    emulated PX4 / ArduPilot autopilots behind real MAVLink,    —
                ``fcs-sitl vehicles``
``swarm``       one real ``fcs-companion`` process per emulated vehicle,    emulator, radio,
                lock-step or real time, ``fcs-sitl swarm``                  batch, metrics,
                                                                            records, progress
``experiments`` the paper's experiments: definitions, sweeps, tables,       batch, metrics,
                figures, ``fcs-sitl experiment``                            records, progress
``bench``       speed and memory benchmarks, ``fcs-sitl bench`` and         batch, swarm,
                ``bench-daemon``                                            records, allocator
``autopilots``  real companions against real ArduCopter SITL / PX4 SIH     swarm, radio, batch,
                (or the emulator, as a process), ``fcs-sitl autopilots``    records
``cli``         the ``fcs-sitl`` command line                               allocator; the
                                                                            commands by name
==============  ==========================================================  =====================

The batch engine never imports MAVLink code (``fcs_companion.mavlink``,
pymavlink), and the emulator never imports the batch engine, the swarm or the
experiments.
"""

__all__: list[str] = []
