//! Secrets the server makes once and keeps (`server_keys`, migration 0004):
//! each is 256 random bits from the OS-seeded CSPRNG, made on first use.

use rand::RngCore;

use super::{Store, StoreError, UnixMs, db};

/// The key that seals page tokens (`api::page_tokens`).
const PAGE_TOKEN_KEY: &str = "page_token";

impl Store {
    /// The page-token key: the stored one, or a new one stored now. Two
    /// servers starting on one file at once agree (the first insert wins).
    pub(crate) async fn page_token_key(&self) -> Result<[u8; 32], StoreError> {
        self.server_key(PAGE_TOKEN_KEY).await
    }

    async fn server_key(&self, name: &str) -> Result<[u8; 32], StoreError> {
        let mut fresh = [0u8; 32];
        rand::rng().fill_bytes(&mut fresh);
        let mut tx = self.begin_write().await?;
        db::query(
            "INSERT INTO server_keys (name, secret, created_at) VALUES (?, ?, ?) \
             ON CONFLICT (name) DO NOTHING",
        )
        .bind(name)
        .bind(&fresh[..])
        .bind(UnixMs::now().0)
        .execute(&mut *tx)
        .await?;
        let stored: Vec<u8> = db::query_scalar("SELECT secret FROM server_keys WHERE name = ?")
            .bind(name)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        stored
            .try_into()
            .map_err(|_| StoreError::corrupt(format!("server key {name} is not 32 bytes")))
    }
}
