// The emulator's two seeded generators, the very sequences of the Python emulator's (so a
// lockstep run's frames are a function of its seed, whichever side computes them):
//
// * PyRandom: CPython's random.Random (MT19937, seeded by init_by_array from the integer's 32-bit
//   words), its random() and randrange(n) - the fault injector's draws;
// * Pcg64Normal: numpy's PCG64 (XSL-RR 128/64) and its ziggurat standard_normal() - the F/T
//   sensor's noise. Its state comes from numpy.random.default_rng(seed).bit_generator.state
//   (SeedSequence's hashing stays on the Python side).
#pragma once

#include <cmath>
#include <cstdint>

#include "opspace/ziggurat.hpp"

namespace opspace {

class PyRandom {
 public:
  explicit PyRandom(uint64_t seed = 0) { seed_int(seed); }

  void seed_int(uint64_t seed) {
    uint32_t key[2];
    int len = 0;
    key[len++] = static_cast<uint32_t>(seed);
    if (seed >> 32) key[len++] = static_cast<uint32_t>(seed >> 32);
    init_by_array(key, len);
  }

  uint32_t genrand_uint32() {
    if (index_ >= N) twist();
    uint32_t y = mt_[index_++];
    y ^= (y >> 11);
    y ^= (y << 7) & 0x9d2c5680u;
    y ^= (y << 15) & 0xefc60000u;
    y ^= (y >> 18);
    return y;
  }

  double random() {  // random_random: 53 bits
    const uint32_t a = genrand_uint32() >> 5, b = genrand_uint32() >> 6;
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0);
  }

  uint32_t getrandbits(int k) { return genrand_uint32() >> (32 - k); }  // 1 <= k <= 32

  uint64_t randrange(uint64_t n) {  // _randbelow_with_getrandbits, n < 2^32
    if (n == 0) return 0;
    int k = 0;
    while ((n >> k) != 0) ++k;  // n.bit_length()
    uint64_t r = getrandbits(k);
    while (r >= n) r = getrandbits(k);
    return r;
  }

 private:
  static constexpr int N = 624, M = 397;
  uint32_t mt_[N];
  int index_ = N + 1;

  void init_genrand(uint32_t s) {
    mt_[0] = s;
    for (int i = 1; i < N; ++i) mt_[i] = 1812433253u * (mt_[i - 1] ^ (mt_[i - 1] >> 30)) + static_cast<uint32_t>(i);
    index_ = N;
  }

  void init_by_array(const uint32_t* key, int len) {
    init_genrand(19650218u);
    int i = 1, j = 0;
    for (int k = (N > len ? N : len); k; --k) {
      mt_[i] = (mt_[i] ^ ((mt_[i - 1] ^ (mt_[i - 1] >> 30)) * 1664525u)) + key[j] + static_cast<uint32_t>(j);
      ++i;
      ++j;
      if (i >= N) {
        mt_[0] = mt_[N - 1];
        i = 1;
      }
      if (j >= len) j = 0;
    }
    for (int k = N - 1; k; --k) {
      mt_[i] = (mt_[i] ^ ((mt_[i - 1] ^ (mt_[i - 1] >> 30)) * 1566083941u)) - static_cast<uint32_t>(i);
      ++i;
      if (i >= N) {
        mt_[0] = mt_[N - 1];
        i = 1;
      }
    }
    mt_[0] = 0x80000000u;
    index_ = N;
  }

  void twist() {
    for (int k = 0; k < N; ++k) {
      const uint32_t y = (mt_[k] & 0x80000000u) | (mt_[(k + 1) % N] & 0x7fffffffu);
      mt_[k] = mt_[(k + M) % N] ^ (y >> 1) ^ ((y & 1u) ? 0x9908b0dfu : 0u);
    }
    index_ = 0;
  }
};

class Pcg64Normal {
 public:
  Pcg64Normal() = default;
  Pcg64Normal(uint64_t state_hi, uint64_t state_lo, uint64_t inc_hi, uint64_t inc_lo)
      : state_((static_cast<u128>(state_hi) << 64) | state_lo), inc_((static_cast<u128>(inc_hi) << 64) | inc_lo) {}

  uint64_t next_uint64() {
    state_ = state_ * kMultiplier + inc_;
    const uint64_t x = static_cast<uint64_t>(state_ >> 64) ^ static_cast<uint64_t>(state_);
    const unsigned rot = static_cast<unsigned>(state_ >> 122);
    return (x >> rot) | (x << ((64 - rot) & 63));
  }

  double next_double() { return static_cast<double>(next_uint64() >> 11) * (1.0 / 9007199254740992.0); }

  double standard_normal() {  // numpy's random_standard_normal
    namespace z = ziggurat;
    for (;;) {
      uint64_t r = next_uint64();
      const int idx = static_cast<int>(r & 0xff);
      r >>= 8;
      const int sign = static_cast<int>(r & 0x1);
      const uint64_t rabs = (r >> 1) & 0x000fffffffffffffULL;
      double x = static_cast<double>(rabs) * z::wi_double[idx];
      if (sign & 0x1) x = -x;
      if (rabs < z::ki_double[idx]) return x;
      if (idx == 0) {
        for (;;) {
          const double xx = -z::nor_inv_r * std::log1p(-next_double());
          const double yy = -std::log1p(-next_double());
          if (yy + yy > xx * xx) return ((rabs >> 8) & 0x1) ? -(z::nor_r + xx) : z::nor_r + xx;
        }
      } else {
        if (((z::fi_double[idx - 1] - z::fi_double[idx]) * next_double() + z::fi_double[idx]) < std::exp(-0.5 * x * x))
          return x;
      }
    }
  }

 private:
  using u128 = unsigned __int128;
  static constexpr u128 kMultiplier = (static_cast<u128>(2549297995355413924ULL) << 64) | 4865540595714422341ULL;
  u128 state_ = 0, inc_ = 1;
};

}  // namespace opspace
