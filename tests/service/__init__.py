"""Tests of diagd as a service: config file, sd_notify, metrics, SIGHUP reload, units (#17)."""
