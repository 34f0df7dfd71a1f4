"""Devices: the hardware behind a small Protocol, and its simulated siblings."""

from piezoctl.devices.base import Device, DeviceError, DeviceLimits, open_device

__all__ = ["Device", "DeviceError", "DeviceLimits", "open_device"]
