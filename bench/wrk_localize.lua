-- wrk's script for `make bench-load` (bench/load.py): POST /v1/localize in a closed loop with
-- the multipart body the locust RestUser sends (read from the file RELOC_BENCH_BODY), counting
-- the answers by outcome. wrk is a C load generator: it costs the shared cores far less than
-- locust's Python clients, so the server under test keeps more of them.
--
-- By hand: RELOC_BENCH_BODY=body.bin wrk -t 1 -c 8 -d 15s -s bench/wrk_localize.lua \
--   http://127.0.0.1:8000/v1/localize

local file = assert(io.open(os.getenv("RELOC_BENCH_BODY"), "rb"))
wrk.method = "POST"
wrk.body = file:read("*a")
file:close()
wrk.headers["Content-Type"] = "multipart/form-data; boundary=relocbenchboundary"

local threads = {}

function setup(thread)
  table.insert(threads, thread)
end

function init(args)
  localized, shed, other = 0, 0, 0
end

function response(status, headers, body)
  if status == 503 then
    shed = shed + 1
  elseif status == 200 and body:find('"status"%s*:%s*"localized"') then
    localized = localized + 1
  else
    other = other + 1
  end
end

function done(summary, latency, requests)
  local ok, refused, bad = 0, 0, 0
  for _, thread in ipairs(threads) do
    ok = ok + thread:get("localized")
    refused = refused + thread:get("shed")
    bad = bad + thread:get("other")
  end
  io.write(string.format(
    '{"seconds": %.3f, "requests": %d, "localized": %d, "shed": %d, "other": %d, ' ..
    '"socket_errors": %d, "p50_ms": %.3f, "p99_ms": %.3f}\n',
    summary.duration / 1e6, summary.requests, ok, refused, bad,
    summary.errors.connect + summary.errors.read + summary.errors.write +
    summary.errors.timeout, latency:percentile(50) / 1e3, latency:percentile(99) / 1e3))
end
