// Frame lengths with bit stuffing, a byte at a time (bus/timing.py's table-driven form, and its
// bit-by-bit definition, are the oracle: tests/test_plant_core.py compares them on random frames).
//
// Stuffing state after some bits: 0 = no bit yet, else 1 + 4 * last_bit + (run - 1), run 1..4 (a
// run of 5 inserts a stuff bit, which starts a run of 1 of the opposite value).
#include "opspace/timing.hpp"

#include <array>
#include <stdexcept>
#include <string>

namespace opspace {

namespace {

struct Step {
  uint8_t state, stuff, last;  // the state after, stuff bits inserted, 1 if the last bit caused one
};

Step step_bit(int state, int bit) {
  if (state == 0) return {static_cast<uint8_t>(1 + 4 * bit), 0, 0};
  const int last = (state - 1) / 4, run = (state - 1) % 4 + 1;
  if (bit != last) return {static_cast<uint8_t>(1 + 4 * bit), 0, 0};
  if (run == 4) return {static_cast<uint8_t>(1 + 4 * (1 - bit)), 1, 1};
  return {static_cast<uint8_t>(state + 1), 0, 0};
}

struct Tables {
  // [width 1..8][state 0..8][value]
  std::array<std::array<std::array<Step, 256>, 9>, 9> chunk{};
  std::array<uint16_t, 256> crc15{};
  Tables() {
    for (int width = 1; width <= 8; ++width)
      for (int state = 0; state < 9; ++state)
        for (int value = 0; value < (1 << width); ++value) {
          int st = state, n = 0, last = 0;
          for (int i = width - 1; i >= 0; --i) {
            const Step s = step_bit(st, (value >> i) & 1);
            st = s.state;
            n += s.stuff;
            last = s.stuff;
          }
          chunk[width][state][value] = Step{static_cast<uint8_t>(st), static_cast<uint8_t>(n), static_cast<uint8_t>(last)};
        }
    for (int byte = 0; byte < 256; ++byte) {
      int crc = byte << 7;
      for (int i = 0; i < 8; ++i) {
        crc = (crc & 0x4000) ? ((crc << 1) ^ 0x4599) : (crc << 1);
        crc &= 0x7FFF;
      }
      crc15[byte] = static_cast<uint16_t>(crc);
    }
  }
};

const Tables& tables() {
  static const Tables t;
  return t;
}

// feed ``width`` bits of ``value`` (most significant first) through the stuffing state
inline void feed(int& state, int& stuff, int& last, uint32_t value, int width) {  // NOLINT
  const auto& T = tables().chunk;
  while (width > 0) {
    const int w = width > 8 ? 8 : width;
    const Step s = T[w][state][(value >> (width - w)) & ((1u << w) - 1)];
    state = s.state;
    stuff += s.stuff;
    last = s.last;
    width -= w;
  }
}

inline void crc_bits(int& crc, uint32_t value, int width) {
  for (int i = width - 1; i >= 0; --i) {
    const int bit = static_cast<int>((value >> i) & 1u);
    const int nxt = bit ^ ((crc >> 14) & 1);
    crc = (crc << 1) & 0x7FFF;
    if (nxt) crc ^= 0x4599;
  }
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
  int state = 0, stuff = 0, last = 0, crc = 0, bits = 0;
  auto put = [&](uint32_t v, int w) {
    feed(state, stuff, last, v, w);
    crc_bits(crc, v, w);
    bits += w;
  };
  put(0, 1);  // SOF
  if (extended) {
    put(id >> 18, 11);
    put(3, 2);  // SRR IDE
    put(id & 0x3FFFF, 18);
  } else {
    put(id, 11);
  }
  put(0, 3);  // RTR (a data frame), IDE / r1, r0
  put(static_cast<uint32_t>(len), 4);
  const auto& C = tables().crc15;
  for (int i = 0; i < len; ++i) {
    feed(state, stuff, last, data[i], 8);
    crc = ((crc << 8) & 0x7FFF) ^ C[((crc >> 7) ^ data[i]) & 0xFF];
    bits += 8;
  }
  feed(state, stuff, last, static_cast<uint32_t>(crc), 15);  // the CRC, itself stuffed
  bits += 15;
  return FrameBits{bits + stuff + 10 + 3, 0, stuff};
}

FrameBits fd_frame_bits(uint32_t id, const uint8_t* data, int len, bool extended, bool brs) {
  const int code = fd_dlc(len);
  int state = 0, stuff = 0, last = 0, arb_bits = 0;
  auto arb = [&](uint32_t v, int w) {
    feed(state, stuff, last, v, w);
    arb_bits += w;
  };
  arb(0, 1);
  if (extended) {
    arb(id >> 18, 11);
    arb(3, 2);
    arb(id & 0x3FFFF, 18);
    arb(0b010, 3);  // RRS FDF res
  } else {
    arb(id, 11);
    arb(0b0010, 4);  // RRS IDE FDF res
  }
  arb(brs ? 1 : 0, 1);
  const int arb_stuff = stuff;
  // the data phase: ESI, DLC, data; a stuff condition on the dynamic region's last bit is met by
  // the fixed stuff bit before the stuff count, not by a second bit
  int data_stuff = 0, data_bits = 5;
  feed(state, data_stuff, last, static_cast<uint32_t>(code), 5);  // ESI (0) and the DLC
  for (int i = 0; i < len; ++i) {
    feed(state, data_stuff, last, data[i], 8);
    data_bits += 8;
  }
  if (last) data_stuff -= 1;
  const int crc_len = len <= 16 ? 17 : 21;
  const int fixed_field = 4 + crc_len;
  const int fixed_stuff = 1 + (fixed_field - 1) / 4;
  const int dbits = data_bits + data_stuff + fixed_field + fixed_stuff + 1;  // + the CRC delimiter
  const int nominal = arb_bits + arb_stuff + 2 + 7 + 3;                     // ACK ACKdel EOF IFS
  const int total_stuff = arb_stuff + data_stuff + fixed_stuff;
  if (!brs) return FrameBits{nominal + dbits, 0, total_stuff};
  return FrameBits{nominal, dbits, total_stuff};
}

double BusTiming::duration_s(uint32_t id, const uint8_t* data, int len, bool extended) const {
  const FrameBits b = fd ? fd_frame_bits(id, data, len, extended, true) : classic_frame_bits(id, data, len, extended);
  return b.nominal_bits / bitrate + b.data_bits / (fd ? data_bitrate : bitrate);
}

}  // namespace opspace
