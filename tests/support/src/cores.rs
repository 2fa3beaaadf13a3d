//! CPU-bound test work spread over the machine's cores: the naga checks translate each of some
//! thousand specializations on their own, and on one thread they left the second core of the CI
//! machine idle for most of a minute (docs/DESIGN.md, "Testing").

/// `f` applied to every item on `available_parallelism` threads, the results in the items' order.
/// Items are dealt round-robin, so neighbours of similar cost (one shader's specializations sit
/// together) land on different threads. A panic in `f` fails the caller with its own message.
pub fn map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, items.len().max(1));
    let mut out: Vec<(usize, R)> = std::thread::scope(|s| {
        let f = &f;
        let workers: Vec<_> = (0..threads)
            .map(|t| s.spawn(move || (t..items.len()).step_by(threads).map(|i| (i, f(&items[i]))).collect::<Vec<_>>()))
            .collect();
        workers.into_iter().flat_map(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p))).collect()
    });
    out.sort_by_key(|&(i, _)| i);
    out.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn keeps_the_order_and_every_item() {
        let items: Vec<u32> = (0..1001).collect();
        assert_eq!(super::map(&items, |&i| i * 3), items.iter().map(|i| i * 3).collect::<Vec<_>>());
        assert!(super::map(&[] as &[u32], |&i| i).is_empty());
    }
}
