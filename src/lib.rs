pub use worldtokens_engine as engine;
