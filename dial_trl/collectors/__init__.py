"""TorchRL collectors: the grouped multi-intent collector of DIAL §3.2."""
