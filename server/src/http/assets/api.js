// The JSON API under /api/v1/, with the token kept for this tab only
// (sessionStorage) and sent as a bearer header, as gRPC clients send it.

const KEY = "trunkcal.token";
const NAME = "trunkcal.name";

export const token = {
  get: () => sessionStorage.getItem(KEY),
  set: (t, name) => {
    sessionStorage.setItem(KEY, t);
    sessionStorage.setItem(NAME, name || "");
  },
  name: () => sessionStorage.getItem(NAME) || "",
  clear: () => {
    sessionStorage.removeItem(KEY);
    sessionStorage.removeItem(NAME);
  },
};

// A refusal with the server's own message and code.
export class ApiFailure extends Error {
  constructor(status, code, message) {
    super(message);
    this.status = status;
    this.code = code;
  }
}

export async function api(path, { method = "GET", body } = {}) {
  const headers = { Accept: "application/json" };
  const t = token.get();
  if (t) headers.Authorization = `Bearer ${t}`;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  let res;
  try {
    res = await fetch(`/api/v1/${path}`, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (e) {
    throw new ApiFailure(0, "UNAVAILABLE", `cannot reach the server: ${e.message}`);
  }
  let data = null;
  try {
    data = await res.json();
  } catch {
    throw new ApiFailure(res.status, "UNKNOWN", `the server answered ${res.status} without JSON`);
  }
  if (!res.ok) {
    const e = data && data.error ? data.error : {};
    throw new ApiFailure(res.status, e.code || "UNKNOWN", e.message || `HTTP ${res.status}`);
  }
  return data;
}
