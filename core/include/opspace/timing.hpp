// CAN and CAN FD frame lengths with bit stuffing (bus/timing.py is the Python side and oracle):
// the exact bits of one concrete frame on the wire, and how long they take.
#pragma once

#include <cstdint>

namespace opspace {

struct FrameBits {
  int nominal_bits = 0;  // at the arbitration rate, stuff bits and intermission included
  int data_bits = 0;     // at the data rate (CAN FD with BRS)
  int stuff_bits = 0;
};

FrameBits classic_frame_bits(uint32_t id, const uint8_t* data, int len, bool extended = false);
FrameBits fd_frame_bits(uint32_t id, const uint8_t* data, int len, bool extended = false, bool brs = true);

struct BusTiming {
  double bitrate = 1e6;
  bool fd = false;
  double data_bitrate = 5e6;
  // every frame is FD with BRS on an FD bus
  double duration_s(uint32_t id, const uint8_t* data, int len, bool extended = false) const;
};

}  // namespace opspace
