// Shared activation arenas: PyTorch's CPU allocator, routed into shared memory while a silo
// holds a compute slot (runtime/arena.py builds this file and explains why).
//
// A region of `slots` arenas is reserved (MAP_SHARED | MAP_ANONYMOUS) in the fork server before
// it forks the silos, so every silo maps the same pages. Each arena starts with a header: a
// process-shared robust mutex and a table of blocks carved from the arena in offset order. A
// block is free (owner 0) or held by a pid. While this thread has entered arena k, allocations
// of at least `min_bytes` take a free block of arena k of about their size, or carve a new one;
// everything else, and whatever does not fit, goes to the allocator that was installed before.
// A block stays held until its tensor dies, in whichever process and arena scope that happens,
// so a tensor kept past the step is never handed to another silo. Blocks of dead holders are
// freed when the next holder enters.
#include <c10/core/Allocator.h>
#include <c10/core/CPUAllocator.h>

#include <errno.h>
#include <pthread.h>
#include <signal.h>
#include <sys/mman.h>
#include <unistd.h>

#include <atomic>
#include <cstdint>
#include <cstring>

namespace {

constexpr uint64_t kReady = 0x66656463646c6172ULL;  // "fedcdlar": the header is initialised
constexpr uint64_t kBusy = 1;                       // a process is initialising it
constexpr uint32_t kMaxBlocks = 8192;
constexpr uint64_t kAlign = 4096;
constexpr int kPopulateWrite = 23;  // MADV_POPULATE_WRITE (Linux 5.14)

struct Block {
  uint64_t offset;  // from the arena's start
  uint64_t size;
  int32_t owner;  // pid of the holder, 0 when free
  int32_t unused;
};

struct Header {
  std::atomic<uint64_t> state;
  pthread_mutex_t mu;
  uint64_t bytes;   // the arena's size, header included
  uint64_t top;     // the next offset to carve
  uint64_t held;    // bytes in held blocks
  uint32_t nblocks;
  uint32_t unused;
  Block blocks[kMaxBlocks];
};

char* g_base = nullptr;  // the region, reserved before the fork and never unmapped
uint64_t g_slot_bytes = 0;
int g_slots = 0;
uint64_t g_min_bytes = 65536;
c10::Allocator* g_prev = nullptr;
c10::DeleterFnPtr g_prev_delete = nullptr;
pid_t g_installer = 0;  // the process that installed the routing (not a child it forks)
uint64_t g_populated[64];  // per arena: how far this process has mapped the carved pages
thread_local int tl_slot = -1;
std::atomic<uint64_t> g_taken{0}, g_spilled{0};

uint64_t round_up(uint64_t n) { return (n + kAlign - 1) / kAlign * kAlign; }

Header* header(int k) { return reinterpret_cast<Header*>(g_base + uint64_t(k) * g_slot_bytes); }

uint64_t first_offset() { return round_up(sizeof(Header)); }

void lock(Header* h) {
  if (pthread_mutex_lock(&h->mu) == EOWNERDEAD) pthread_mutex_consistent(&h->mu);
}

void unlock(Header* h) { pthread_mutex_unlock(&h->mu); }

void init_header(Header* h) {
  uint64_t expected = 0;
  if (h->state.compare_exchange_strong(expected, kBusy)) {
    pthread_mutexattr_t attr;
    pthread_mutexattr_init(&attr);
    pthread_mutexattr_setpshared(&attr, PTHREAD_PROCESS_SHARED);
    pthread_mutexattr_setrobust(&attr, PTHREAD_MUTEX_ROBUST);
    pthread_mutex_init(&h->mu, &attr);
    pthread_mutexattr_destroy(&attr);
    h->bytes = g_slot_bytes;
    h->top = first_offset();
    h->held = 0;
    h->nblocks = 0;
    h->state.store(kReady);
    return;
  }
  while (h->state.load() != kReady) usleep(100);
}

void* take(int k, size_t n) {
  Header* h = header(k);
  const uint64_t want = round_up(n);
  void* p = nullptr;
  lock(h);
  int best = -1;
  for (uint32_t i = 0; i < h->nblocks; ++i) {  // the smallest free block within 1.5x the request
    const Block& b = h->blocks[i];
    if (b.owner == 0 && b.size >= want && b.size <= want + want / 2 &&
        (best < 0 || b.size < h->blocks[best].size)) {
      best = int(i);
      if (b.size == want) break;
    }
  }
  if (best < 0 && h->nblocks < kMaxBlocks && h->top + want <= h->bytes) {
    best = int(h->nblocks++);
    h->blocks[best] = Block{h->top, want, 0, 0};
    h->top += want;
  }
  if (best >= 0) {
    h->blocks[best].owner = int32_t(getpid());
    h->held += h->blocks[best].size;
    p = reinterpret_cast<char*>(h) + h->blocks[best].offset;
  }
  unlock(h);
  return p;
}

bool in_region(const void* p) {
  const char* c = static_cast<const char*>(p);
  return g_base != nullptr && c >= g_base && c < g_base + uint64_t(g_slots) * g_slot_bytes;
}

void give_back(void* p) {
  char* c = static_cast<char*>(p);
  Header* h = header(int(uint64_t(c - g_base) / g_slot_bytes));
  const uint64_t offset = uint64_t(c - reinterpret_cast<char*>(h));
  lock(h);
  uint32_t lo = 0, hi = h->nblocks;
  while (lo < hi) {
    const uint32_t mid = (lo + hi) / 2;
    if (h->blocks[mid].offset < offset) lo = mid + 1; else hi = mid;
  }
  // only the holder frees: a process forked from it inherits its tensors, not its blocks
  if (lo < h->nblocks && h->blocks[lo].offset == offset && h->blocks[lo].owner == int32_t(getpid())) {
    h->held -= h->blocks[lo].size;
    h->blocks[lo].owner = 0;
  }
  unlock(h);
}

void routed_delete(void* p) {
  if (p == nullptr) return;
  if (in_region(p)) give_back(p); else g_prev_delete(p);
}

struct Routing final : c10::Allocator {
  c10::DataPtr allocate(size_t n) override {
    const int k = tl_slot;
    if (k >= 0 && n >= g_min_bytes && getpid() == g_installer) {
      if (void* p = take(k, n)) {
        g_taken++;
        return {p, p, &routed_delete, c10::Device(c10::DeviceType::CPU)};
      }
      g_spilled++;
    }
    c10::DataPtr d = g_prev->allocate(n);
    void* p = d.release_context();  // a raw allocation of the allocator before (checked at install)
    return {p, p, &routed_delete, c10::Device(c10::DeviceType::CPU)};
  }
  c10::DeleterFnPtr raw_deleter() const override { return &routed_delete; }
  void copy_data(void* dest, const void* src, std::size_t count) const override {
    default_copy_data(dest, src, count);
  }
};

Routing g_routing;

}  // namespace

extern "C" {

// Before the fork: reserve `slots` arenas of `slot_bytes` each. 0 on success, else errno.
int fedcdl_arena_reserve(int slots, uint64_t slot_bytes) {
  if (g_base != nullptr) return slots <= g_slots ? 0 : EEXIST;
  if (slots <= 0 || slots > 64 || slot_bytes < 2 * first_offset()) return EINVAL;
  void* p = mmap(nullptr, uint64_t(slots) * slot_bytes, PROT_READ | PROT_WRITE,
                 MAP_SHARED | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
  if (p == MAP_FAILED) return errno;
  g_base = static_cast<char*>(p);
  g_slot_bytes = round_up(slot_bytes);
  g_slots = slots;
  return 0;
}

int fedcdl_arena_slots() { return g_base == nullptr ? 0 : g_slots; }

// In a forked process: route this process's CPU allocations through the arenas.
// 0 on success; -1: no region; -2: the allocator before has no raw deleter; -3: not installed.
int fedcdl_arena_install(uint64_t min_bytes) {
  if (g_base == nullptr) return -1;
  if (g_prev != nullptr) return 0;
  c10::Allocator* prev = c10::GetCPUAllocator();
  if (prev->raw_deleter() == nullptr) return -2;
  g_prev = prev;
  g_prev_delete = prev->raw_deleter();
  g_min_bytes = min_bytes;
  g_installer = getpid();
  for (int k = 0; k < g_slots; ++k) {
    init_header(header(k));
    g_populated[k] = first_offset();
  }
  c10::SetCPUAllocator(&g_routing, 255);
  return c10::GetCPUAllocator() == &g_routing ? 0 : -3;
}

// Free the blocks of dead holders, map the pages carved so far, and route this thread's
// allocations into arena k until fedcdl_arena_leave.
int fedcdl_arena_enter(int k) {
  if (g_prev == nullptr || k < 0 || k >= g_slots) return -1;
  Header* h = header(k);
  lock(h);
  for (uint32_t i = 0; i < h->nblocks; ++i) {
    Block& b = h->blocks[i];
    if (b.owner != 0 && kill(b.owner, 0) != 0 && errno == ESRCH) {
      h->held -= b.size;
      b.owner = 0;
    }
  }
  const uint64_t top = h->top;
  unlock(h);
  if (top > g_populated[k]) {  // one call instead of a fault a page (best effort)
    madvise(reinterpret_cast<char*>(h) + g_populated[k], top - g_populated[k], kPopulateWrite);
    g_populated[k] = top;
  }
  tl_slot = k;
  return 0;
}

void fedcdl_arena_leave() { tl_slot = -1; }

// Allocations served by an arena and those that did not fit, in this process so far.
uint64_t fedcdl_arena_taken() { return g_taken.load(); }
uint64_t fedcdl_arena_spilled() { return g_spilled.load(); }

// Arena k: bytes carved so far (*carved) and bytes held by `pid` (0: by anyone).
uint64_t fedcdl_arena_held(int k, int32_t pid, uint64_t* carved) {
  if (g_base == nullptr || k < 0 || k >= g_slots) return 0;
  Header* h = header(k);
  if (h->state.load() != kReady) {
    if (carved) *carved = 0;
    return 0;
  }
  uint64_t held = 0;
  lock(h);
  for (uint32_t i = 0; i < h->nblocks; ++i)
    if (h->blocks[i].owner != 0 && (pid == 0 || h->blocks[i].owner == pid)) held += h->blocks[i].size;
  if (carved) *carved = h->top - first_offset();
  unlock(h);
  return held;
}

}  // extern "C"
