"""Read diagd's DTCs with a plain udsoncan client: any ISO 14229 tester works the same way.

    python docs/examples/read_dtcs.py --interface socketcan --channel vcan0
    python docs/examples/read_dtcs.py -i udp_multicast          # diagd's loopback-only default group

Only python-can, can-isotp and udsoncan: nothing from diagd, on purpose.
"""

import argparse
import sys

import can
import isotp
import udsoncan
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection
from udsoncan.exceptions import NegativeResponseException, TimeoutException

STATUS_BITS = ("TF", "TFTOC", "PDTC", "CDTC", "TNCSLC", "TFSLC", "TNCTOC", "WIR")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("-i", "--interface", default="socketcan")
    ap.add_argument("-c", "--channel", default=None)
    ap.add_argument(
        "--mask", type=lambda s: int(s, 0), default=0xFF, help="status mask (0xFF: all)"
    )
    args = ap.parse_args()
    kwargs = {}
    channel = args.channel
    if args.interface == "udp_multicast":
        channel = channel or "ff11::7079:6469:6167"  # interface-local: never leaves the host
        kwargs["hop_limit"] = 0
    channel = channel or "vcan0"
    bus = can.Bus(interface=args.interface, channel=channel, **kwargs)
    notifier = can.Notifier(bus, [], timeout=0.1)
    stack = isotp.NotifierBasedCanStack(
        bus,
        notifier,
        address=isotp.Address(isotp.AddressingMode.Normal_11bits, txid=0x7E1, rxid=0x7E9),
        params={"tx_padding": 0xAA, "tx_data_min_length": 8},
    )
    config = dict(udsoncan.configs.default_client_config)
    config["request_timeout"] = 3.0
    try:
        with Client(PythonIsoTpConnection(stack), config=config) as client:
            resp = client.get_dtc_by_status_mask(args.mask)
            dtcs = resp.service_data.dtcs
            if not dtcs:
                print("no DTCs")
            for dtc in dtcs:
                status = dtc.status.get_byte_as_int()
                bits = " ".join(b for i, b in enumerate(STATUS_BITS) if status >> i & 1)
                print(f"{dtc.id_iso()}  status 0x{status:02X}  {bits}")
    except (TimeoutException, NegativeResponseException) as exc:
        print(f"read_dtcs: {exc}", file=sys.stderr)
        return 1
    finally:
        notifier.stop()
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
