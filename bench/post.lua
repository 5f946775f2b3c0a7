-- wrk script for plans-bench: POST one fixed body to every request.
-- Environment: PLANS_BENCH_BODY (file with the body), PLANS_BENCH_CONTENT_TYPE,
-- PLANS_BENCH_HEADER ("Name: value", optional), PLANS_BENCH_RATE (requests/s per wrk thread;
-- 0 = closed loop: each connection sends again as soon as its answer arrives).
-- Open loop: arrivals are due every 1/rate s; a connection takes the next due time and waits for it.
-- An arrival that finds every connection busy is counted in `late` (the offered rate was not met).
local ffi = require("ffi")
ffi.cdef [[
  typedef struct { long tv_sec; long tv_nsec; } plans_timespec;
  int clock_gettime(int clock_id, plans_timespec *tp);
]]
local ts = ffi.new("plans_timespec")
local function now_ms()
  ffi.C.clock_gettime(1, ts) -- CLOCK_MONOTONIC
  return tonumber(ts.tv_sec) * 1e3 + tonumber(ts.tv_nsec) / 1e6
end

local f = assert(io.open(os.getenv("PLANS_BENCH_BODY"), "rb"))
wrk.method = "POST"
wrk.body = f:read("*a")
f:close()
wrk.headers["Content-Type"] = os.getenv("PLANS_BENCH_CONTENT_TYPE")
local extra = os.getenv("PLANS_BENCH_HEADER") or ""
if #extra > 0 then
  local name, value = extra:match("^([^:]+):%s*(.*)$")
  wrk.headers[name] = value
end

local rate = tonumber(os.getenv("PLANS_BENCH_RATE") or "0")
late = 0
local next_due = nil

if rate > 0 then
  function delay()
    local now = now_ms()
    next_due = next_due or now
    local wait = next_due - now
    if wait < -1 then late = late + 1 end
    next_due = next_due + 1000 / rate
    return math.max(0, wait)
  end
end

local threads = {}
function setup(thread) table.insert(threads, thread) end

function done(summary, latency, requests)
  local late_total = 0
  for _, t in ipairs(threads) do late_total = late_total + (t:get("late") or 0) end
  local e = summary.errors
  io.write(string.format(
    'PLANS_BENCH_JSON {"requests":%d,"duration_us":%d,"bytes":%d,"late":%d,' ..
    '"errors":{"connect":%d,"read":%d,"write":%d,"status":%d,"timeout":%d},' ..
    '"latency_us":{"p50":%.1f,"p90":%.1f,"p95":%.1f,"p99":%.1f,"max":%.1f,"mean":%.1f}}\n',
    summary.requests, summary.duration, summary.bytes, late_total,
    e.connect, e.read, e.write, e.status, e.timeout,
    latency:percentile(50), latency:percentile(90), latency:percentile(95), latency:percentile(99),
    latency.max, latency.mean))
end
