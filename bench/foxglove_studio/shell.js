// The smallest web shell around @foxglove/studio-base's App (what packages/studio-web does):
// an in-memory app configuration, one layout (ours) in an in-memory layout storage, and the
// Foxglove WebSocket data source. Deep link: ?ds=foxglove-websocket&ds.url=...&layoutId=odomlab
// Studio 1.48 speaks the subprotocol foxglove.websocket.v1; foxglove-sdk 0.30 (station bridge)
// accepts only its new name, foxglove.sdk.v1, for the same protocol (Lichtblick added the name in
// late 2025). Offer both names and report the old one to the app's own check.
function offerSdkName() {
  const Native = self.WebSocket;
  self.WebSocket = class extends Native {
    constructor(url, protocols) {
      const p = [].concat(protocols ?? []);
      super(url, p.includes("foxglove.websocket.v1") ? ["foxglove.sdk.v1", ...p] : protocols);
    }
    get protocol() {
      const p = super.protocol;
      return p === "foxglove.sdk.v1" ? "foxglove.websocket.v1" : p;
    }
  };
}
offerSdkName();
// the app opens its socket in a worker (chunk 9450, self-contained): the same shim there
const NativeWorker = window.Worker;
window.Worker = class extends NativeWorker {
  constructor(url, opts) {
    const u = String(url);
    if (!/\/9450\.[0-9a-f]+\.js$/.test(u)) { super(url, opts); return; }
    const src = `(${offerSdkName.toString()})(); importScripts(${JSON.stringify(u)});`;
    super(URL.createObjectURL(new Blob([src], { type: "text/javascript" })), opts);
  }
};
(async () => {
  const data = await (await fetch("layout.json")).json();
  const now = new Date().toISOString();
  const layouts = new Map([["odomlab", {
    id: "odomlab", name: "odomlab", permission: "CREATOR_WRITE",
    baseline: { data, savedAt: now }, working: undefined, syncInfo: undefined,
  }]]);
  const layoutStorage = {
    async list() { return [...layouts.values()]; },
    async get(_ns, id) { return layouts.get(id); },
    async put(_ns, l) { layouts.set(l.id, l); return l; },
    async delete(_ns, id) { layouts.delete(id); },
    async importLayouts() {},
  };
  const values = new Map([
    ["launchPreference", "web"], ["telemetry.telemetryEnabled", false],
    ["telemetry.crashReportingEnabled", false], ["hideSignInPrompt", true],
    ["ui.open-dialog-startup", false], ["colorScheme", "light"],
    ["enableNewImagePanel", true],
  ]);
  const listeners = new Map();
  const appConfiguration = {
    get: (k) => values.get(k),
    async set(k, v) { values.set(k, v); (listeners.get(k) ?? []).forEach((cb) => cb(v)); },
    addChangeListener(k, cb) { listeners.set(k, [...(listeners.get(k) ?? []), cb]); },
    removeChangeListener(k, cb) { listeners.set(k, (listeners.get(k) ?? []).filter((f) => f !== cb)); },
  };
  if (window.initI18n) await window.initI18n();
  ReactDOM.render(
    React.createElement(window.App, {
      deepLinks: [window.location.href],
      appConfiguration,
      dataSources: [new window.FoxgloveWebSocketDataSourceFactory()],
      layoutStorage,
      extensionLoaders: [],
      enableGlobalCss: true,
    }),
    document.getElementById("root"),
  );
})().catch((e) => { document.body.innerText = "shell error: " + e.stack; console.error(e); });
