"""The QRNN forecaster: modules and config (qrnn), TorchScript artifact I/O (export).

Nothing is re-exported here, so importing one submodule does not pull in the others.
"""
