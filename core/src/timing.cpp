#include "opspace/timing.hpp"

#include <stdexcept>
#include <vector>

namespace opspace {

namespace {

void push_bits(std::vector<int>& out, uint32_t value, int width) {
  for (int i = width - 1; i >= 0; --i) out.push_back(static_cast<int>((value >> i) & 1u));
}

void header_bits(std::vector<int>& out, uint32_t id, bool extended) {
  out.push_back(0);  // SOF
  if (extended) {
    push_bits(out, id >> 18, 11);
    out.push_back(1);  // SRR
    out.push_back(1);  // IDE
    push_bits(out, id & 0x3FFFF, 18);
  } else {
    push_bits(out, id, 11);
  }
}

int crc15(const std::vector<int>& bits) {
  int crc = 0;
  for (int bit : bits) {
    const int nxt = bit ^ ((crc >> 14) & 1);
    crc = (crc << 1) & 0x7FFF;
    if (nxt) crc ^= 0x4599;
  }
  return crc;
}

// stuff bits a transmitter inserts (5 equal bits -> 1); ``stuff_after_last`` false for the FD
// dynamic region, whose last-bit stuff condition the fixed stuff bit meets
int count_stuff_bits(const std::vector<int>& bits, size_t begin, size_t end, bool stuff_after_last) {
  int stuffed = 0, run_bit = -1, run_len = 0;
  for (size_t i = begin; i < end; ++i) {
    const int bit = bits[i];
    if (bit == run_bit) {
      ++run_len;
    } else {
      run_bit = bit;
      run_len = 1;
    }
    if (run_len == 5) {
      if (i + 1 < end || stuff_after_last) ++stuffed;
      run_bit = 1 - bit;
      run_len = 1;
    }
  }
  return stuffed;
}

int fd_dlc(int len) {
  static const int lengths[] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};
  for (int i = 0; i < 16; ++i)
    if (lengths[i] == len) return i;
  throw std::invalid_argument(std::to_string(len) + " bytes is not a CAN FD payload length");
}

}  // namespace

FrameBits classic_frame_bits(uint32_t id, const uint8_t* data, int len, bool extended) {
  if (len > 8) throw std::invalid_argument("classic CAN carries at most 8 data bytes");
  std::vector<int> bits;
  bits.reserve(160);
  header_bits(bits, id, extended);
  bits.push_back(0);  // RTR (a data frame)
  bits.push_back(0);  // IDE / r1
  bits.push_back(0);  // r0
  push_bits(bits, static_cast<uint32_t>(len), 4);
  for (int i = 0; i < len; ++i) push_bits(bits, data[i], 8);
  push_bits(bits, static_cast<uint32_t>(crc15(bits)), 15);
  const int stuff = count_stuff_bits(bits, 0, bits.size(), true);
  return FrameBits{static_cast<int>(bits.size()) + stuff + 10 + 3, 0, stuff};
}

FrameBits fd_frame_bits(uint32_t id, const uint8_t* data, int len, bool extended, bool brs) {
  const int code = fd_dlc(len);
  std::vector<int> bits;
  bits.reserve(640);
  header_bits(bits, id, extended);
  if (!extended) {
    for (int b : {0, 0, 1, 0}) bits.push_back(b);  // RRS IDE FDF res
  } else {
    for (int b : {0, 1, 0}) bits.push_back(b);  // RRS FDF res
  }
  bits.push_back(brs ? 1 : 0);
  const size_t arb_len = bits.size();
  bits.push_back(0);  // ESI
  push_bits(bits, static_cast<uint32_t>(code), 4);
  for (int i = 0; i < len; ++i) push_bits(bits, data[i], 8);
  const int dyn_stuff = count_stuff_bits(bits, 0, bits.size(), false);
  const int arb_stuff = count_stuff_bits(bits, 0, arb_len, true);
  const int data_stuff = dyn_stuff - arb_stuff;
  const int crc_len = len <= 16 ? 17 : 21;
  const int fixed_field = 4 + crc_len;
  const int fixed_stuff = 1 + (fixed_field - 1) / 4;
  const int data_phase = static_cast<int>(bits.size() - arb_len);
  const int data_bits = data_phase + data_stuff + fixed_field + fixed_stuff + 1;
  const int nominal_bits = static_cast<int>(arb_len) + arb_stuff + 2 + 7 + 3;
  if (!brs) return FrameBits{nominal_bits + data_bits, 0, dyn_stuff + fixed_stuff};
  return FrameBits{nominal_bits, data_bits, dyn_stuff + fixed_stuff};
}

double BusTiming::duration_s(uint32_t id, const uint8_t* data, int len, bool extended) const {
  const FrameBits b = fd ? fd_frame_bits(id, data, len, extended, true) : classic_frame_bits(id, data, len, extended);
  return b.nominal_bits / bitrate + b.data_bits / (fd ? data_bitrate : bitrate);
}

}  // namespace opspace
