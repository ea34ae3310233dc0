"""The run store: one NeXus-style HDF5 file per run, appended and flushed point by point.

A run file holds everything about one run: the procedure, its parameters, the bench
description, the labctl / h5py / HDF5 versions, the command line, UTC start and end times, the
exit status (``success`` / ``aborted`` / ``failed`` with the error message), the random seed,
links to the runs it used, and the data as NXdata groups (``signal`` / ``axes`` attributes, SI
``units`` on every numeric dataset) so h5web and silx show a default plot. The layout and its
schema version are documented in ``docs/runfile.md``.

Write mode (chosen knowingly, proved by ``tests/test_store.py::test_kill_9_*``): *plain* HDF5
(not SWMR), default (earliest) file format, and ``H5Fflush`` after every appended point. A run
killed at any moment, even by ``kill -9``, leaves a file that plain ``h5py.File(path, "r")``
opens, with every point flushed before the kill; its status attribute still says
``running``, which readers report as ``incomplete``. SWMR was rejected: it forbids creating
groups, datasets and attributes once streaming starts (results, links and figures are added
during and after a run), and a killed SWMR file opens only with ``swmr=True`` (its superblock
stays marked "open for writing").

A full disk or a file-size limit never corrupts a run file: before every write the writer
checks that what it may add fits, keeping a reserve for the close
(:mod:`~labctl.core.store.space`), and refuses the write with ``StorageError`` (exit 3)
otherwise; a write that fails anyway is abandoned without crashing HDF5, and
:mod:`~labctl.core.store.repair` (``labctl runs repair``) makes such a file readable again.

A writer holds HDF5's exclusive file lock (``flock``) while the file is open; the kernel
releases it when the process dies. Readers use it to tell a live run (``running``) from a
dead one (``incomplete``), and open a live file with ``locking=False``.

The package has one module per job: :mod:`~labctl.core.store.writer` (``RunStore``, ``Run``,
``Stream``), :mod:`~labctl.core.store.reader` (``open_run``, ``list_runs``, ``RunRecord``) and
:mod:`~labctl.core.store.hdf5` (how both encode text, attributes, units and names; the schema
version). Each imports only the standard library at top level (numpy and h5py are imported
when a file is written or read), so ``from labctl.core.store.writer import RunStore`` is cheap
anywhere. Users read runs through :mod:`labctl.store`.

Typical use::

    store = RunStore(out_dir)
    run = store.create("map", params={...}, bench={...}, command_line=sys.argv, seed=None)
    with run:
        s = run.stream("captures", {"u": "1", "twr": "1", "A_f": "m"}, signal="twr", axes=["u"])
        s.append(u=0.1, twr=0.02, A_f=1e-6)      # written and flushed at once
        run.write_nxdata("twr_map", signal=("twr", twr, "1"),
                         axes=[("phi2", p2, "rad"), ("phi3", p3, "rad")], default=True)
        run.set_results({"twr_min": 0.0})
    rec = open_run(run.path)
"""
