//! The connection: [`Client`] and its service stubs, with what every
//! service's methods share (the message size limit, pagination, driving a
//! request stream and its response together).

use std::future::Future;
use std::time::Duration;

use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use trunkcal_proto::v1::admin_service_client::AdminServiceClient;
use trunkcal_proto::v1::calibration_service_client::CalibrationServiceClient;
use trunkcal_proto::v1::drift_service_client::DriftServiceClient;
use trunkcal_proto::v1::fuse_service_client::FuseServiceClient;
use trunkcal_proto::v1::job_service_client::JobServiceClient;
use trunkcal_proto::v1::recipient_service_client::RecipientServiceClient;
use trunkcal_proto::v1::session_service_client::SessionServiceClient;

use super::retry::{RetryPolicy, new_request_id};
use crate::error::Result;
use crate::transport::{BearerAuth, ConnectOptions, Token, connect_channel};

/// The server's message size limit (16 MiB); the client accepts as much.
const MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

/// The transport under every service stub: the channel, with the bearer
/// token added to each request.
type AuthChannel = InterceptedService<Channel, BearerAuth>;

/// A connection to a trunkcal server. Cheap to clone. `Debug` never shows
/// the token.
#[derive(Clone, Debug)]
pub struct Client {
    url: String,
    channel: Channel,
    auth: BearerAuth,
    retry: RetryPolicy,
    pub(super) recipients: RecipientServiceClient<AuthChannel>,
    pub(super) sessions: SessionServiceClient<AuthChannel>,
    pub(super) calibrations: CalibrationServiceClient<AuthChannel>,
    pub(super) jobs: JobServiceClient<AuthChannel>,
    pub(super) fuse: FuseServiceClient<AuthChannel>,
    pub(super) drift: DriftServiceClient<AuthChannel>,
    pub(super) admin: AdminServiceClient<AuthChannel>,
}

macro_rules! limited {
    ($client:ident, $channel:expr, $auth:expr) => {
        $client::with_interceptor($channel, $auth.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    };
}

impl Client {
    /// Connects (eagerly: an unreachable server fails here) within
    /// `timeout`, without a token and, for `https://`, trusting the system's
    /// roots.
    pub async fn connect(url: &str, timeout: Duration) -> Result<Client> {
        Self::connect_with(url, &ConnectOptions::new().timeout(timeout)).await
    }

    /// Connects as `opts` say: the token is checked before anything is sent
    /// (a token that cannot be metadata fails here, not on the first call),
    /// then the channel is opened eagerly with [`connect_channel`].
    pub async fn connect_with(url: &str, opts: &ConnectOptions) -> Result<Client> {
        let auth = BearerAuth::new(opts.token.as_ref())?;
        let channel = connect_channel(url, opts).await?;
        Ok(Self::build(url, channel, auth, RetryPolicy::default()))
    }

    /// The same connection retrying as `policy` says
    /// ([`RetryPolicy::never`]: one attempt only).
    pub fn with_retry(mut self, policy: RetryPolicy) -> Client {
        self.retry = policy;
        self
    }

    pub fn retry_policy(&self) -> RetryPolicy {
        self.retry
    }

    /// The same connection with another token (`None`: none).
    pub fn with_token(&self, token: Option<&Token>) -> Result<Client> {
        Ok(Self::build(
            &self.url,
            self.channel.clone(),
            BearerAuth::new(token)?,
            self.retry,
        ))
    }

    fn build(url: &str, channel: Channel, auth: BearerAuth, retry: RetryPolicy) -> Client {
        Client {
            url: url.to_string(),
            recipients: limited!(RecipientServiceClient, channel.clone(), auth),
            sessions: limited!(SessionServiceClient, channel.clone(), auth),
            calibrations: limited!(CalibrationServiceClient, channel.clone(), auth),
            jobs: limited!(JobServiceClient, channel.clone(), auth),
            fuse: limited!(FuseServiceClient, channel.clone(), auth),
            drift: limited!(DriftServiceClient, channel.clone(), auth),
            admin: limited!(AdminServiceClient, channel.clone(), auth),
            channel,
            auth,
            retry,
        }
    }

    /// Sends `call(request_id)` with one fresh id, retried as the policy
    /// says with that same id on every attempt.
    pub(super) async fn once<T, Fut>(&self, mut call: impl FnMut(String) -> Fut) -> Result<T>
    where
        Fut: Future<Output = Result<T>>,
    {
        let id = new_request_id();
        self.retry.run(|| call(id.clone())).await
    }

    /// The underlying channel (no token on it), e.g. for health checks.
    pub fn channel(&self) -> &Channel {
        &self.channel
    }

    /// Whether requests carry a bearer token.
    pub fn has_token(&self) -> bool {
        self.auth.has_token()
    }

    pub fn url(&self) -> &str {
        &self.url
    }
}

/// Every item of a paginated list, in order: `fetch` gets a page token ("" for
/// the first page) and returns that page's items and the next token ("" after
/// the last page).
pub(super) async fn all_pages<T, Fut>(mut fetch: impl FnMut(String) -> Fut) -> Result<Vec<T>>
where
    Fut: Future<Output = Result<(Vec<T>, String)>>,
{
    let mut out = Vec::new();
    let mut token = String::new();
    loop {
        let (items, next) = fetch(token).await?;
        out.extend(items);
        if next.is_empty() {
            return Ok(out);
        }
        token = next;
    }
}

/// Polls `send` and `receive` together until `receive` is done, which
/// decides: the sender (if it has not finished) is dropped then. Returns the
/// sender's output if it finished, and the receiver's.
pub async fn drive<S: Future, R: Future>(send: S, receive: R) -> (Option<S::Output>, R::Output) {
    tokio::pin!(send, receive);
    let mut sent = None;
    loop {
        tokio::select! {
            s = &mut send, if sent.is_none() => sent = Some(s),
            r = &mut receive => return (sent, r),
        }
    }
}
