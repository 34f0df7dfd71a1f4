"""Devices: the hardware behind a small Protocol, and its simulated siblings."""

from piezoctl.devices.base import Device, DeviceLimits, open_device

__all__ = ["Device", "DeviceLimits", "open_device"]
